"""An exported package compiled for this machine and called through cffi.

Owns no equation: `HostController` runs the package's NAME_init / NAME_step (and
NAME_set_limits, the sample counter k of the state) as the firmware would (the tests
compare it with `step.sampled_step` in CasADi's VM, and `rmfc sampled --controller
exported` closes the loop with it). The header and the source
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
#define {up}_ERR_GATE ...
#define {up}_SATURATED ...
typedef {real} {prefix}_real;
typedef struct {{ const {prefix}_real *theta0; ...; }} {prefix}_params;
typedef struct {{
    {prefix}_real q_min[...]; {prefix}_real q_max[...]; {prefix}_real qd_max[...];
    {prefix}_real dq_max[...];
}} {prefix}_limits;
typedef struct {{
    {prefix}_real z[...]; unsigned long long k; {prefix}_limits limits;
    {prefix}_real q_last[...]; unsigned long rejected; unsigned long missed;
    unsigned long saturated[...]; int has_last; ...;
}} {prefix}_state;
extern const {prefix}_params {prefix}_default_params;
extern const {prefix}_limits {prefix}_export_limits;
int {prefix}_init({prefix}_state *state, const {prefix}_params *params);
int {prefix}_set_limits({prefix}_state *state, const {prefix}_limits *limits);
int {prefix}_step({prefix}_state *state, const {prefix}_real qbar[], const {prefix}_real qdbar[],
    {prefix}_real tau_out[]);
"""
    return HostSource(f"{prefix}_export", source.replace(include, header), cdef)


def _header_number(header: str, macro: str) -> float:
    """The value of `#define macro value` in a header (a C literal, `f` suffix allowed)."""
    for line in header.splitlines():
        parts = line.split()
        if len(parts) >= 3 and parts[:2] == ["#define", macro]:
            return float(parts[2].rstrip("fF"))
    raise ValueError(f"{macro} is not defined")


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
        header = files[f"{prefix}.h"]
        self.sample_time = _header_number(header, f"{prefix.upper()}_SAMPLE_TIME")

    def init(self, params: object = None) -> int:
        """NAME_init with `params` (None: the embedded defaults)."""
        return int(self._init(self.state, self.ffi.NULL if params is None else params))

    def step(
        self, t: float | None, qbar: np.ndarray, qdbar: np.ndarray
    ) -> tuple[int, np.ndarray]:
        """NAME_step; returns (status, tau as float64). t = k Ts (a multiple of the sample
        time) first sets the state's sample counter to k, as a firmware resuming at sample k
        would; t None steps at the counter the state has."""
        if t is not None:
            self.set_sample(round(float(t) / self.sample_time))
        for i in range(self.n):
            self._q[i] = float(qbar[i])
            self._qd[i] = float(qdbar[i])
        status = int(self._step(self.state, self._q, self._qd, self._tau))
        return status, np.array([self._tau[i] for i in range(self.n)], dtype=float)

    def set_sample(self, k: int) -> None:
        """The state's sample counter: the next step runs at t = k Ts."""
        self.state.k = int(k)

    def set_limits(self, **bounds: object) -> int:
        """NAME_set_limits with the state's bounds, those named (q_min=..., one number per
        joint) replaced; returns the status."""
        limits = self.ffi.new(f"{self.prefix}_limits *", self.state.limits)
        for name, row in bounds.items():
            for i, v in enumerate(row):
                getattr(limits, name)[i] = float(v)
        return int(getattr(self.lib, f"{self.prefix}_set_limits")(self.state, limits))

    def as_step_fn(self) -> StepFn:
        """The controller as a step function of a sampled-data run (period k at k Ts)."""

        def step(k: int, t: float, qbar: np.ndarray, qdbar: np.ndarray) -> tuple[int, np.ndarray]:
            self.set_sample(k)
            return self.step(None, qbar, qdbar)

        return step

    def z_bytes(self) -> bytes:
        """The controller state z, byte for byte."""
        return bytes(self.ffi.buffer(self.state.z))

    def state_bytes(self) -> bytes:
        """The whole NAME_state, byte for byte."""
        return bytes(self.ffi.buffer(self.state))

    def saturated_counts(self) -> list[int]:
        """Per joint, the committed steps that clamped its torque (NAME_state.saturated)."""
        return [int(v) for v in self.state.saturated]

    def z(self) -> np.ndarray:
        """The controller state z = [qM; qdM; theta; vartheta] (implicit: and delta, s^)."""
        return np.frombuffer(self.ffi.buffer(self.state.z), dtype=self.dtype).astype(float)
