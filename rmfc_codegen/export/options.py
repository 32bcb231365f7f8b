"""The options of an export and their bounds: `ExportOptions`, the constants of the
command line (default sample time, prefix, seed, precisions, theta0 sources), the status
codes of the generated API, and the names a C prefix may not take (with `names`).

Owns no equation: only the user's input. Every bound that is broken raises
`rmfc_codegen.errors.ExportOptionsError` naming the option (`--prefix`, `--precision`, ...).
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

from rmfc_codegen.config import RULE_BASES
from rmfc_codegen.discrete import DEFAULT_DISCRETISATION, DISCRETISATIONS, MAX_SLIDING_TIME
from rmfc_codegen.errors import ExportOptionsError
from rmfc_codegen.export.names import prefix_problem

DEFAULT_SAMPLE_TIME = 1e-3  # s: the paper's integration step and noise period
DEFAULT_PREFIX = "rmfc"
DEFAULT_SEED = 0  # seed of the random theta0 embedded in the package
PRECISIONS = ("double", "float")
THETA0_SOURCES = ("random", "nominal")  # paper Section V / Remark 4 (spec Section 6)
MAX_PREFIX_LENGTH = 31  # C99 guarantees 31 significant characters of external identifiers
# The firmware's loop lag the implicit step is designed for (`discrete.lag_factor`): at most
# MAX_DELAY samples of computation delay and a velocity filter of at most MAX_FILTER_TIME s.
MAX_DELAY = 100
MAX_FILTER_TIME = 1.0
MAX_VARTHETA_LEAK = 100.0  # 1/s: a leak time constant down to 10 ms (r_vartheta = 1)

# Status codes of NAME_init / NAME_step (documented in the generated README and header).
STATUS_CODES = (
    ("OK", 0, "success: tau_out holds the torque, the state advanced by one period"),
    ("ERR_INPUT", 1, "a measurement, a bound or an initial value is NaN or infinite"),
    ("ERR_NONFINITE", 2, "the step would make tau or a controller state entry non-finite"),
    ("ERR_ARGUMENT", 3, "a NULL pointer, a zeroed state never passed to NAME_init, or a "
     "theta0 outside the parameter box, or bounds out of order"),
    ("ERR_GATE", 4, "a measurement outside the plausibility gate (NAME_limits): q, qd "
     "or the jump of q since the last accepted sample"),
)
# A flag, not a code: OR-ed into NAME_OK when the step clamped a joint's torque to its effort
# limit (and held that joint's adaptation, issue 11). Never set with an error code, so
# (status & ~NAME_SATURATED) is NAME_OK or one of the codes above.
SATURATED_FLAG = ("SATURATED", 16, "a flag OR-ed into OK: a joint's torque was clamped to its "
                  "effort limit and its adaptation held (NAME_state.saturated counts)")

# C99 keywords: a prefix may not be one of them (nor a <math.h> name, below).
C_KEYWORDS = frozenset(
    "auto break case char const continue default do double else enum extern float for goto "
    "if inline int long register restrict return short signed sizeof static struct switch "
    "typedef union unsigned void volatile while _Bool _Complex _Imaginary".split()
)

# Math functions of <math.h> with a float version `NAMEf`; CasADi emits the double ones.
DOUBLE_MATH = frozenset(
    "acos acosh asin asinh atan atan2 atanh cbrt ceil copysign cos cosh erf erfc exp exp2 "
    "expm1 fabs fdim floor fma fmax fmin fmod hypot ldexp lgamma log log10 log1p log2 pow "
    "remainder round sin sinh sqrt tan tanh tgamma trunc".split()
)


@dataclass(frozen=True)
class ExportOptions:
    """Everything besides the arm that determines the exported bytes."""

    prefix: str = DEFAULT_PREFIX
    precision: str = "double"
    sample_time: float = DEFAULT_SAMPLE_TIME
    rule_base: str = "grid"
    seed: int = DEFAULT_SEED
    theta0: str = "random"  # "nominal": least-squares fit to the arm file's own model
    # The plausibility gate's bounds, one number per joint (None: `limits.default_limits`).
    q_min: tuple[float, ...] | None = None
    q_max: tuple[float, ...] | None = None
    qd_max: tuple[float, ...] | None = None
    dq_max: tuple[float, ...] | None = None
    # issue 11: the robust term's discretisation (`rmfc_codegen.discrete`); the effort
    # limits tau is clamped to (None: the arm's `effort` fields where every joint has one;
    # effort_clamp False: never); the loop lag the implicit step assumes (`discrete.
    # lag_factor`): computation delay in samples and the velocity filter's time constant.
    discretisation: str = DEFAULT_DISCRETISATION
    effort: tuple[float, ...] | None = None
    effort_clamp: bool = True
    delay: int = 0
    velocity_filter: float = 0.0
    # the time over which the implicit robust term removes the predicted sliding error (0:
    # one sample, deadbeat; `discrete.NOISY_SLIDING_TIME` for noisy sensors)
    sliding_time: float = 0.0
    # Long runs under noise (docs/discrete-rmfc.md "Long runs"): vartheta's leakage
    # (`config.VARTHETA_LEAK`, 0: the paper's law) and the omega box's lower bound per joint
    # (None: the design's, `config.Adaptation.omega_min` / `design.defaults`).
    vartheta_leak: float = 0.0
    omega_min: tuple[float, ...] | None = None

    @property
    def theta0_text(self) -> str:
        """How theta0 was made, for the generated comments."""
        if self.theta0 == "nominal":
            return f"fitted to the arm's model (Remark 4), prior seed {self.seed}"
        return f"random, seed {self.seed} (paper Section V), clipped into the box"


def validate_prefix(prefix: object) -> str:
    """Return `prefix` if it is a safe C identifier: it names C symbols and file names, so
    only ASCII letters, digits and `_`, starting with a letter (no `_X` / `__` reserved
    names, no path separators), at most 31 characters, not a keyword or <math.h> name, and
    none of the collisions of `export.names` (a file or target of the package, a standard
    header, identifiers alike in 31 characters, C99's reserved library names)."""
    if not isinstance(prefix, str) or not re.fullmatch(r"[A-Za-z][A-Za-z0-9_]*", prefix):
        raise ExportOptionsError(
            f"--prefix: {prefix!r} is not a C identifier (an ASCII letter, then letters, "
            "digits or _)"
        )
    if len(prefix) > MAX_PREFIX_LENGTH:
        raise ExportOptionsError(f"--prefix: {len(prefix)} characters, at most {MAX_PREFIX_LENGTH}")
    if prefix in C_KEYWORDS or prefix in DOUBLE_MATH or prefix.rstrip("f") in DOUBLE_MATH:
        raise ExportOptionsError(f"--prefix: {prefix!r} is a reserved C or <math.h> name")
    if prefix.lower().startswith("casadi"):
        raise ExportOptionsError(f"--prefix: {prefix!r} would clash with the CasADi kernel's names")
    problem = prefix_problem(prefix)  # files, headers, targets, 31 characters (export.names)
    if problem:
        raise ExportOptionsError(f"--prefix: {problem}")
    return prefix


def validate_options(options: ExportOptions) -> ExportOptions:
    """Check every option against its bound; return them (the error names the option)."""
    validate_prefix(options.prefix)
    if options.precision not in PRECISIONS:
        raise ExportOptionsError(f"--precision: {options.precision!r} is not one of {PRECISIONS}")
    if options.rule_base not in RULE_BASES:
        raise ExportOptionsError(f"--rule-base: {options.rule_base!r} is not one of {RULE_BASES}")
    ts = options.sample_time
    if isinstance(ts, bool) or not isinstance(ts, float | int) or not 0 < ts <= 1.0:
        raise ExportOptionsError(f"--sample-time: {ts!r} s must be a number in (0, 1] s")
    if isinstance(options.seed, bool) or not isinstance(options.seed, int) or options.seed < 0:
        raise ExportOptionsError(f"--seed: {options.seed!r} must be a non-negative integer")
    if options.theta0 not in THETA0_SOURCES:
        raise ExportOptionsError(f"--theta0: {options.theta0!r} is not one of {THETA0_SOURCES}")
    if options.discretisation not in DISCRETISATIONS:
        raise ExportOptionsError(f"--discretisation: {options.discretisation!r} is not one of "
                                 f"{DISCRETISATIONS}")
    if options.effort is not None and not (len(options.effort) > 0 and all(
            _is_real(v) and math.isfinite(v) and v > 0 for v in options.effort)):
        raise ExportOptionsError(f"--effort: {options.effort!r} must be finite numbers > 0 "
                                 "(N m or N), one per joint")
    d = options.delay
    if isinstance(d, bool) or not isinstance(d, int) or not 0 <= d <= MAX_DELAY:
        raise ExportOptionsError(f"--delay: {d!r} samples must be an integer in [0, {MAX_DELAY}]")
    _check_range("--velocity-filter", options.velocity_filter, MAX_FILTER_TIME, "s")
    _check_range("--sliding-time", options.sliding_time, MAX_SLIDING_TIME, "s")
    _check_range("--vartheta-leak", options.vartheta_leak, MAX_VARTHETA_LEAK, "1/s")
    if options.omega_min is not None and not (len(options.omega_min) > 0 and all(
            _is_real(v) and math.isfinite(v) and v > 0 for v in options.omega_min)):
        raise ExportOptionsError(f"--omega-min: {options.omega_min!r} must be finite numbers "
                                 "> 0, one per joint")
    return options


def _check_range(option: str, value: object, upper: float, unit: str) -> None:
    """A finite real in [0, upper], else one message naming the option and the range."""
    if not (_is_real(value) and math.isfinite(value) and 0 <= value <= upper):
        raise ExportOptionsError(f"{option}: {value!r} {unit} must be a number in "
                                 f"[0, {upper:g}] {unit}")


def _is_real(x: object) -> bool:
    return isinstance(x, float | int) and not isinstance(x, bool)
