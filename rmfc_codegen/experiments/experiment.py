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
from rmfc_codegen.errors import ExperimentError

# theta0 sources: "random" is the paper's draw (Section V: beta ~ U(-10, 10), omega ~ U(0, 2)
# clipped into the box, initialise.random_theta0); "random-in-box" draws omega over its box
# (design.random_theta0_in_box, the scale-free reading for arms other than the paper's);
# "nominal" is the least-squares fit to the design model (Remark 4, initialise.nominal_theta0).
THETA0_SOURCES = ("random", "random-in-box", "nominal")
CONTINUOUS_BACKENDS = ("vm", "integrator", "driver", "numpy")
SAMPLED_CONTROLLERS = ("exported", "casadi")
PRECISIONS = ("double", "float")
OUTPUT_PERIOD = 1e-3  # s between stored samples of a continuous run (RMS, max, figures)
MAX_STORED_SAMPLES = 50_000_000  # per array column: 50 000 s at OUTPUT_PERIOD (~400 MB)
MAX_SAMPLED_HORIZON = 1e4  # s: `rmfc sampled`'s bound on the horizon


@dataclass(frozen=True)
class Continuous:
    """The controller in continuous time with the plant: one RK4 step of `step` s over the
    whole closed loop (plant, reference model, controller, adaptation), on `backend`
    (None: the fastest this installation offers, `simulate.default_backend`)."""

    step: float
    backend: str | None = None


@dataclass(frozen=True)
class Sampled:
    """The controller once per sample period `sample_time` with the measurement and the
    torque held (zero-order hold), the plant by CVODES in between. `controller`: "exported"
    (the exported C package, compiled for this machine) or "casadi" (the same step by
    CasADi's virtual machine, double only)."""

    sample_time: float
    controller: str = "exported"
    precision: str = "double"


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
    elif isinstance(loop, Sampled):
        check_horizon(e.horizon, MAX_SAMPLED_HORIZON)
        ts = loop.sample_time
        if not (_is_number(ts) and math.isfinite(ts) and 0 < ts <= 1.0):
            raise ExperimentError(f"--sample-time: {ts!r} s must be a number in (0, 1] s")
        if loop.controller not in SAMPLED_CONTROLLERS:
            raise ExperimentError(f"--controller must be one of {', '.join(SAMPLED_CONTROLLERS)}")
        if loop.precision not in PRECISIONS:
            raise ExperimentError(f"--precision must be one of {', '.join(PRECISIONS)}")
        if loop.controller == "casadi" and loop.precision != "double":
            raise ExperimentError("--precision: the CasADi controller runs in double only")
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
