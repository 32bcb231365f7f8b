"""An experiment as plain data: what to run, never how.

An `Experiment` names the design model (the arm the controller was designed on), the plant
(the arm it controls), the controller's configuration, where theta0 comes from, how the loop
is closed (continuous RK4 at a step, or sampled once per period by the exported step), the
horizon, the seed and the initial offset. `experiments.runner.run` turns one into a `Result`;
`experiments.writer` writes results; `rmfc paper`, `rmfc simulate` and `rmfc sampled` only
build experiments (`experiments.presets`) and call those two.

Everything here is a frozen dataclass of numbers, strings, derive Arms and the config
dataclasses, so an experiment pickles (a campaign can ship it to a worker) and hashes into a
key. `check_experiment` validates it before any long work starts; each message names the
option and the bound it broke (`ExperimentError`, exit code 2 on the command line).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from rmfc_codegen.config import RMFCConfig
from rmfc_codegen.discrete import (
    DEFAULT_DISCRETISATION,
    DISCRETISATIONS,
    MAX_SLIDING_TIME,
    NOISY_SLIDING_TIME,
)
from rmfc_codegen.errors import ExperimentError

# theta0 sources: "random" is the paper's draw (Section V: beta ~ U(-10, 10), omega ~ U(0, 2)
# clipped into the box, initialise.random_theta0); "random-in-box" draws omega over its box
# (design.random_theta0_in_box, the scale-free reading for arms other than the paper's);
# "nominal" is the least-squares fit to the design model (Remark 4, initialise.nominal_theta0).
THETA0_SOURCES = ("random", "random-in-box", "nominal")
CONTINUOUS_BACKENDS = ("vm", "integrator", "driver", "numpy")
CONTINUOUS_METHODS = ("rk4", "ros2", "etd2")  # simulate.METHODS
SAMPLED_CONTROLLERS = ("exported", "casadi")
# What integrates a sampled loop's plant: derive's own model by CVODES, or Pinocchio's ABA
# (an engine that did not derive the controller's model; `derive.pinocchio_model`).
PLANT_ENGINES = ("derive", "pinocchio")
# How a sampled loop integrates the derive plant between samples (issue 13): "rk4", a fixed
# step of classical RK4 (`c_loop.PLANT_RK4_SUBSTEPS` a period; the exported controller's
# whole loop then runs in one C call, `experiments.c_loop`), or "cvodes" (CasADi's
# CVODES, called from Python once a period). `plant_solver_of` picks when none is named.
PLANT_SOLVERS = ("rk4", "cvodes")
PRECISIONS = ("double", "float")
OUTPUT_PERIOD = 1e-3  # s between stored samples of a continuous run (RMS, max, figures)
MAX_STORED_SAMPLES = 50_000_000  # per array column: 50 000 s at OUTPUT_PERIOD (~400 MB)
MAX_SAMPLED_HORIZON = 1e4  # s: `rmfc sampled`'s bound on the horizon
# issue 11: a sample period a real arm uses (20 kHz .. 100 Hz), the robust term's
# discretisations (`rmfc_codegen.discrete`), encoder resolution up to 2^30 counts per
# revolution, and a computation delay of at most 100 samples.
SAMPLE_TIME_RANGE = (50e-6, 10e-3)
MAX_COUNTS = 2**30
MAX_DELAY = 100


@dataclass(frozen=True)
class Continuous:
    """The controller in continuous time with the plant: fixed steps of `step` s of
    `method` over the whole closed loop (plant, reference model, controller, adaptation), on
    `backend` (None: the fastest this installation offers, `runner.default_backend`).
    method: one of CONTINUOUS_METHODS, "rk4" (classical RK4, every backend), "ros2" (the
    linearly implicit ROS2 of rmfc_codegen.stiff) or "etd2" (its exponential ETD2RK,
    docs/exponential-layer.md); the last two on backends "driver" and "vm". tau_stats:
    also tau of eq. 15 at every step reduced per output period (mean, min, max) and its
    total variation, so that no figure aliases the chatter (always with "ros2" and "etd2";
    with "rk4" on the driver at one more [tau; ghat] evaluation per step)."""

    step: float
    backend: str | None = None
    method: str = "rk4"
    tau_stats: bool = False
    # the plant's joint friction (viscous N m s/rad, Coulomb N m) and armature (kg m^2), per
    # joint, None: 0 (`perturb.JointTerms`, as `Sampled`'s; not with backend "numpy")
    viscous: tuple[float, ...] | None = None
    coulomb: tuple[float, ...] | None = None
    armature: tuple[float, ...] | None = None

    def __post_init__(self) -> None:
        if self.method not in CONTINUOUS_METHODS:
            raise ExperimentError(f"--method must be one of {', '.join(CONTINUOUS_METHODS)}; "
                                  f"got {self.method!r}")
        if self.method != "rk4" and self.backend not in (None, "driver", "vm"):
            raise ExperimentError(f"--method {self.method} runs on the backends driver and "
                                  f"vm, not {self.backend!r}")


@dataclass(frozen=True)
class Sampled:
    """The controller once per sample period `sample_time` with the measurement and the
    torque held (zero-order hold), the plant by CVODES in between. `controller`: "exported"
    (the exported C package, compiled for this machine) or "casadi" (the same step by
    CasADi's virtual machine, double only). `plant_engine`: one of PLANT_ENGINES."""

    sample_time: float
    controller: str = "exported"
    precision: str = "double"
    plant_engine: str = "derive"
    # issue 11: the robust term's discretisation (`rmfc_codegen.discrete`; None: "implicit",
    # the CasADi step and the exported C alike; `discretisation_of`), the effort limits tau is
    # clamped to (None: the plant arm's `effort` fields where every joint has one, else no
    # clamp; `effort_clamp` False: never), encoder counts per revolution (None: exact q and
    # qd), and the computation delay in samples (`experiments.sensors`).
    discretisation: str | None = None
    effort: tuple[float, ...] | None = None
    effort_clamp: bool = True
    quantisation: int | None = None
    delay: int = 0
    # the plant's joint friction (viscous N m s/rad, Coulomb N m) and armature (kg m^2), per
    # joint, None: 0 (`perturb.JointTerms`; derive plant engine only)
    viscous: tuple[float, ...] | None = None
    coulomb: tuple[float, ...] | None = None
    armature: tuple[float, ...] | None = None
    # one of PLANT_SOLVERS, None: `plant_solver_of`'s choice
    plant_solver: str | None = None
    # s over which the implicit robust term removes the predicted sliding error (0: one
    # sample, deadbeat); None: `discrete.NOISY_SLIDING_TIME` with measurement noise, else 0
    # (`sliding_time_of`)
    sliding_time: float | None = None


@dataclass(frozen=True)
class Experiment:
    """One closed-loop run, as data.

    name: label of the run (the paper's scenario names, e.g. "nominal-noise"); model: the
    derive Arm the controller is designed on (theta0 "nominal" is fitted to it); plant: the
    derive Arm being controlled; config: the controller (noise on/off and its seed inside);
    theta0: one of THETA0_SOURCES; loop: Continuous or Sampled; horizon in s; seed: theta0's
    draw and the "near" points of the nominal fit; offset: q(0) = q_M(0) + offset on every
    joint; metrics: "full" (every metric of `experiments.metrics`) or "paper" (the paper's
    table only, as `rmfc paper` writes it)."""

    name: str
    model: object  # derive.Arm
    plant: object  # derive.Arm
    config: RMFCConfig
    theta0: str
    loop: Continuous | Sampled
    horizon: float
    seed: int = 0
    offset: float = 0.0
    metrics: str = "full"
    # what was done to the plant (name, value), e.g. (("payload_kg", 2.0),): for run.json
    perturbations: tuple[tuple[str, float], ...] = ()


def _is_number(x: object) -> bool:
    return isinstance(x, int | float) and not isinstance(x, bool)


def check_seed(seed: object, option: str = "--seed") -> int:
    """A seed is a non-negative integer (numpy's generators refuse the rest)."""
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ExperimentError(f"{option} must be a non-negative integer, got {seed!r}")
    return seed


def check_horizon(horizon: object, limit: float | None = None) -> float:
    """A positive, finite number of seconds (at most `limit` where given)."""
    if not (_is_number(horizon) and math.isfinite(horizon) and horizon > 0):
        raise ExperimentError(f"--horizon must be a positive number of seconds, got {horizon!r}")
    if limit is not None and horizon > limit:
        raise ExperimentError(f"--horizon: {horizon!r} s must be in (0, {limit:g}] s")
    return float(horizon)


def check_step(config: RMFCConfig, horizon: float, step: object) -> float:
    """The RK4 step must be in (0, 0.01] s and tile the horizon and the noise period."""
    if not (_is_number(step) and math.isfinite(step) and 0 < step <= 0.01):
        raise ExperimentError(f"--step must be in (0, 0.01] s, got {step!r}")
    for what, period in (("--horizon", horizon), ("noise.period", config.noise.period)):
        ratio = period / step
        if abs(ratio - round(ratio)) > 1e-6 * ratio:
            raise ExperimentError(f"{what} {period} s must be a whole multiple of --step {step} s")
    return float(step)


def stored_samples(experiment: Experiment) -> int:
    """Rows of each stored array: what the run must hold in memory."""
    loop = experiment.loop
    period = loop.sample_time if isinstance(loop, Sampled) else max(loop.step, OUTPUT_PERIOD)
    return int(experiment.horizon / period) + 1


def discretisation_of(loop: Sampled) -> str:
    """The loop's discretisation, its default resolved (`Sampled.discretisation`)."""
    return loop.discretisation if loop.discretisation is not None else DEFAULT_DISCRETISATION


def plant_solver_of(loop: Sampled) -> str:
    """The loop's plant solver: `Sampled.plant_solver`, else "rk4" for the exported
    controller (its loop then runs in C, 30 times faster; RK4 at 8 steps a period is closer
    to the exact plant than CVODES at its tolerance, `tests/test_c_loop.py`) and "cvodes"
    for the CasADi controller (the figures of README "Digital RMFC") or with Coulomb
    friction (its tanh(qd / 1e-3) makes the plant too stiff for a fixed step)."""
    if loop.plant_solver is not None:
        return loop.plant_solver
    coulomb = loop.coulomb is not None and any(v != 0 for v in loop.coulomb)
    return "rk4" if loop.controller == "exported" and not coulomb else "cvodes"


def check_joint_terms(e: Experiment, loop: Continuous | Sampled) -> None:
    """--viscous, --coulomb, --armature: n numbers >= 0 each, or None."""
    for name in ("viscous", "coulomb", "armature"):
        values = getattr(loop, name)
        if values is not None and (len(values) != e.config.n or not all(
                _is_number(v) and math.isfinite(v) and v >= 0 for v in values)):
            raise ExperimentError(f"--{name}: {values!r} must be {e.config.n} numbers >= 0")


def sliding_time_of(loop: Sampled, config: RMFCConfig) -> float:
    """The loop's sliding time: `Sampled.sliding_time`, else the noisy sensors' design
    (`discrete.NOISY_SLIDING_TIME`) when the configuration's measurement noise is on and
    deadbeat (0) when it is off."""
    if loop.sliding_time is not None:
        return float(loop.sliding_time)
    return NOISY_SLIDING_TIME if config.noise.enabled else 0.0


def check_sampled_devices(e: Experiment, loop: Sampled) -> None:
    """The issue-11 fields of a sampled loop: discretisation, effort, quantisation, delay."""
    if discretisation_of(loop) not in DISCRETISATIONS:
        raise ExperimentError(f"--discretisation must be one of {', '.join(DISCRETISATIONS)}")
    if loop.effort is not None:
        if len(loop.effort) != e.config.n or not all(
                _is_number(v) and math.isfinite(v) and v > 0 for v in loop.effort):
            raise ExperimentError(f"--effort: {loop.effort!r} must be {e.config.n} numbers "
                                  "> 0 (N m or N)")
    check_joint_terms(e, loop)
    for name in ("viscous", "coulomb", "armature"):
        if getattr(loop, name) is not None and any(getattr(loop, name)) and (
                loop.plant_engine != "derive"):
            raise ExperimentError(f"--{name} runs with --plant-engine derive")
    q = loop.quantisation
    if q is not None and not (isinstance(q, int) and not isinstance(q, bool)
                              and 2 <= q <= MAX_COUNTS):
        raise ExperimentError(f"--quantisation: {q!r} counts per revolution must be an "
                              f"integer in [2, {MAX_COUNTS}]")
    st = loop.sliding_time
    if st is not None and not (_is_number(st) and math.isfinite(st)
                               and 0 <= st <= MAX_SLIDING_TIME):
        raise ExperimentError(f"--sliding-time: {st!r} s must be a number in "
                              f"[0, {MAX_SLIDING_TIME:g}] s")
    d = loop.delay
    if not (isinstance(d, int) and not isinstance(d, bool) and 0 <= d <= MAX_DELAY):
        raise ExperimentError(f"--delay: {d!r} samples must be an integer in [0, {MAX_DELAY}]")
    if (q is not None or d) and loop.controller != "casadi":
        raise ExperimentError("--quantisation and --delay run with --controller casadi")


def check_experiment(experiment: Experiment) -> Experiment:
    """Validate every field against its bound before any work; return the experiment."""
    e = experiment
    check_seed(e.seed)
    if e.theta0 not in THETA0_SOURCES:
        raise ExperimentError(f"--theta0 = {e.theta0!r}: must be one of "
                              f"{', '.join(THETA0_SOURCES)}")
    if not (_is_number(e.offset) and math.isfinite(e.offset)):
        raise ExperimentError(f"--offset must be a finite number, got {e.offset!r}")
    if e.model.n != e.config.n or e.plant.n != e.config.n:
        raise ExperimentError(f"plant: {e.plant.n} joints, the design model {e.model.n}: "
                              "they must be equal")
    loop = e.loop
    if isinstance(loop, Continuous):
        check_horizon(e.horizon)
        if loop.backend is not None and loop.backend not in CONTINUOUS_BACKENDS:
            raise ExperimentError(f"--backend must be one of {', '.join(CONTINUOUS_BACKENDS)};"
                                  f" got {loop.backend!r}")
        check_step(e.config, e.horizon, loop.step)
        check_joint_terms(e, loop)
        if loop.backend == "numpy" and any(
                v is not None and any(v) for v in (loop.viscous, loop.coulomb, loop.armature)):
            raise ExperimentError("--backend numpy: joint friction and armature (--viscous, "
                                  "--coulomb, --armature) run on the CasADi backends")
    elif isinstance(loop, Sampled):
        check_horizon(e.horizon, MAX_SAMPLED_HORIZON)
        ts = loop.sample_time
        lo, hi = SAMPLE_TIME_RANGE
        if not (_is_number(ts) and math.isfinite(ts) and lo <= ts <= hi):
            raise ExperimentError(f"--sample-time: {ts!r} s must be a number in "
                                  f"[{lo:g}, {hi:g}] s")
        if loop.controller not in SAMPLED_CONTROLLERS:
            raise ExperimentError(f"--controller must be one of {', '.join(SAMPLED_CONTROLLERS)}")
        if loop.precision not in PRECISIONS:
            raise ExperimentError(f"--precision must be one of {', '.join(PRECISIONS)}")
        if loop.controller == "casadi" and loop.precision != "double":
            raise ExperimentError("--precision: the CasADi controller runs in double only")
        if loop.plant_engine not in PLANT_ENGINES:
            raise ExperimentError(f"--plant-engine must be one of {', '.join(PLANT_ENGINES)}")
        if loop.plant_engine != "derive" and any(
                v is not None and any(x != 0 for x in v)
                for v in (loop.viscous, loop.coulomb, loop.armature)):
            raise ExperimentError("--plant-engine pinocchio: joint friction and armature "
                                  "(--viscous, --coulomb, --armature) run with "
                                  "--plant-engine derive only")
        if loop.plant_solver is not None and loop.plant_solver not in PLANT_SOLVERS:
            raise ExperimentError(f"--plant-solver must be one of {', '.join(PLANT_SOLVERS)}")
        if loop.plant_solver == "rk4" and loop.coulomb is not None and any(loop.coulomb):
            raise ExperimentError("--plant-solver rk4: Coulomb friction (--coulomb) makes the "
                                  "plant too stiff for a fixed step; use --plant-solver cvodes")
        check_sampled_devices(e, loop)
        if e.config.noise.enabled and abs(e.config.noise.period - ts) > 1e-12:
            raise ExperimentError(f"--noise: the noise period {e.config.noise.period} s must "
                                  "equal --sample-time")
    else:
        raise ExperimentError(f"loop: {loop!r} is neither Continuous nor Sampled")
    rows = stored_samples(e)
    if rows > MAX_STORED_SAMPLES:
        raise ExperimentError(f"--horizon: {e.horizon:g} s stores {rows:,} samples per "
                              f"signal, at most {MAX_STORED_SAMPLES:,}")
    return e
