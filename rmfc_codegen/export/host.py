"""An exported package compiled for this machine and called through cffi.

Owns no equation: `HostController` runs the package's NAME_init / NAME_step as the firmware
would (the tests compare it with `step.sampled_step` in CasADi's VM, and
`rmfc sampled --controller exported` closes the loop with it). The header and the source
are joined into one translation unit (`host_source`) and built by
`rmfc_codegen.compile.load`, whose cffi build is cached.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rmfc_codegen import compile as rc_compile

# A controller: (k, t_k, qbar, qdbar) -> (status, tau) for each period in order.
StepFn = Callable[[int, float, np.ndarray, np.ndarray], tuple[int, np.ndarray]]


@dataclass(frozen=True)
class HostSource:
    """An exported package as one translation unit for `rmfc_codegen.compile.load` (the
    fields its build and cache read: prefix, source, cdef, casadi_int)."""

    prefix: str
    source: str
    cdef: str
    casadi_int: str = "int"


def host_source(files: dict[str, str], prefix: str) -> HostSource:
    """The header and the source of a package joined into one file, and its cffi cdef."""
    header, source = files[f"{prefix}.h"], files[f"{prefix}.c"]
    include = f'#include "{prefix}.h"\n'
    if include not in source:
        raise ValueError(f"{prefix}.c does not include {prefix}.h")
    up = prefix.upper()
    real = "float" if f"typedef float {prefix}_real;" in header else "double"
    cdef = f"""
#define {up}_N ...
#define {up}_N_Z ...
#define {up}_N_THETA ...
#define {up}_OK ...
#define {up}_ERR_INPUT ...
#define {up}_ERR_NONFINITE ...
#define {up}_ERR_ARGUMENT ...
typedef {real} {prefix}_real;
typedef struct {{ const {prefix}_real *theta0; ...; }} {prefix}_params;
typedef struct {{ {prefix}_real z[...]; ...; }} {prefix}_state;
extern const {prefix}_params {prefix}_default_params;
int {prefix}_init({prefix}_state *state, const {prefix}_params *params);
int {prefix}_step({prefix}_state *state, const {prefix}_real qbar[], const {prefix}_real qdbar[],
    {prefix}_real t, {prefix}_real tau_out[]);
"""
    return HostSource(f"{prefix}_export", source.replace(include, header), cdef)


class HostController:
    """One exported controller, compiled for this machine and called through cffi."""

    def __init__(self, files: dict[str, str], prefix: str, cache: Path | None = None):
        self.prefix = prefix
        self.compiled = rc_compile.load(host_source(files, prefix), cache=cache)
        self.ffi, self.lib = self.compiled.ffi, self.compiled.lib
        self.n = int(getattr(self.lib, f"{prefix.upper()}_N"))
        real = self.ffi.typeof(f"{prefix}_real").cname
        self.dtype = np.float32 if real == "float" else np.float64
        self.state = self.ffi.new(f"{prefix}_state *")
        self._init = getattr(self.lib, f"{prefix}_init")
        self._step = getattr(self.lib, f"{prefix}_step")
        self._q = self.ffi.new(f"{prefix}_real[]", self.n)
        self._qd = self.ffi.new(f"{prefix}_real[]", self.n)
        self._tau = self.ffi.new(f"{prefix}_real[]", self.n)

    def init(self, params: object = None) -> int:
        """NAME_init with `params` (None: the embedded defaults)."""
        return int(self._init(self.state, self.ffi.NULL if params is None else params))

    def step(self, t: float, qbar: np.ndarray, qdbar: np.ndarray) -> tuple[int, np.ndarray]:
        """NAME_step at time t; returns (status, tau as float64)."""
        for i in range(self.n):
            self._q[i] = float(qbar[i])
            self._qd[i] = float(qdbar[i])
        status = int(self._step(self.state, self._q, self._qd, float(t), self._tau))
        return status, np.array([self._tau[i] for i in range(self.n)], dtype=float)

    def as_step_fn(self) -> StepFn:
        """The controller as a step function of a sampled-data run."""
        return lambda k, t, qbar, qdbar: self.step(t, qbar, qdbar)

    def state_bytes(self) -> bytes:
        """The whole NAME_state, byte for byte."""
        return bytes(self.ffi.buffer(self.state))

    def z(self) -> np.ndarray:
        """The controller state z = [qM; qdM; theta; vartheta]."""
        return np.frombuffer(self.ffi.buffer(self.state.z), dtype=self.dtype).astype(float)
