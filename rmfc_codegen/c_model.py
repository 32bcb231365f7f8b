"""What C generation produces and takes: its options, the calling facts of each generated
function, the record layout of the closed loop's state, and the generated model itself.

Shared by `rmfc_codegen.generate` (which fills them), `rmfc_codegen.c_source`,
`rmfc_codegen.driver` and `rmfc_codegen.compile` (which read them). No equations.
"""

from __future__ import annotations

from dataclasses import dataclass

# Bump when the emitted text changes for the same input (part of the compile cache key too).
GENERATOR_VERSION = "1"

RECORD_FIELDS = ("q", "qd", "qM", "qdM", "vartheta", "tau", "ghat")  # simulate.py's order


@dataclass(frozen=True)
class GenerateOptions:
    """Options of the generated C.

    `prefix` starts every exported symbol. `casadi_int` is CasADi's integer type (its default
    `long long int`; the cffi declarations follow it). `sample_period` is the period of
    `<prefix>_controller_step` (None: the configured noise period, i.e. one measurement per
    sample). `keep_zeros_table` keeps CasADi's NULL-input fallback table.
    """

    prefix: str = "rmfc"
    casadi_int: str = "long long int"
    sample_period: float | None = None
    keep_zeros_table: bool = False


@dataclass(frozen=True)
class FunctionSpec:
    """Calling facts of one generated CasADi function (all dense vectors)."""

    name: str  # exported C symbol
    nnz_in: tuple[int, ...]
    nnz_out: tuple[int, ...]
    sz_arg: int
    sz_res: int
    sz_iw: int
    sz_w: int
    n_instructions: int


@dataclass(frozen=True)
class Layout:
    """Where the recorded quantities sit in x and in the outputs vector y."""

    n: int
    n_x: int
    n_p: int  # entries of p = theta0, the last input of rhs and outputs
    n_y: int
    q: tuple[int, int]  # (start, stop) into x
    qd: tuple[int, int]
    qM: tuple[int, int]  # noqa: N815 - paper name
    qdM: tuple[int, int]  # noqa: N815 - paper name
    vartheta: tuple[int, int]
    box_reads: tuple[int, int] = (0, 0)  # span of x the box function depends on (set by generate)
    # per gate of `<p>_gates`, the (start, stop) of x whose derivative is exactly 0 when the
    # gate is 0 (build.ClosedLoop.gated); () without a gates function
    gated: tuple[tuple[int, int], ...] = ()

    @property
    def record_width(self) -> int:
        """Entries of one driver record: seven n-vectors (RECORD_FIELDS)."""
        return 7 * self.n


@dataclass(frozen=True)
class GeneratedModel:
    """One generated translation unit and what a caller needs to use it."""

    prefix: str
    source: str
    cdef: str  # cffi declarations of the exported entry points
    functions: tuple[FunctionSpec, ...]
    layout: Layout
    casadi_int: str

    def function(self, key: str) -> FunctionSpec:
        """The spec of `<prefix>_<key>` (e.g. key "rhs")."""
        name = f"{self.prefix}_{key}"
        for spec in self.functions:
            if spec.name == name:
                return spec
        raise KeyError(f"{name} is not in the generated model ({[f.name for f in self.functions]})")
