"""The validated numbers of one simulation run (`Plan`), shared by `simulate.simulate` and
its backends (`rmfc_codegen.backends`), and the measurement-noise samples (spec Section 5).

Owns the run's checks: step, horizon, output decimation, the noise held over whole noise
periods (config.noise.period a whole multiple of the step when noise is on), theta0 and t0.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass

import numpy as np

from rmfc_codegen.build import ClosedLoop
from rmfc_codegen.config import RMFCConfig


def make_noise_samples(config: RMFCConfig, horizon: float) -> np.ndarray:
    """(M x 2n) measurement-noise samples [n_p, n_v] for `horizon` seconds: independent,
    uniform in [noise.low, noise.high], one per noise period, from noise.seed (spec Sec. 5)."""
    count = max(1, math.ceil(horizon / config.noise.period - 1e-9))
    rng = np.random.default_rng(config.noise.seed)
    return rng.uniform(config.noise.low, config.noise.high, size=(count, 2 * config.n))


def _is_real(value: object) -> bool:
    return isinstance(value, numbers.Real) and not isinstance(value, bool)


def _whole_ratio(name: str, value: float, step: float) -> int:
    ratio = value / step
    k = round(ratio)
    if k < 1 or abs(ratio - k) > 1e-9 * max(1.0, ratio):
        raise ValueError(f"{name} = {value!r} must be a whole multiple of step = {step!r}")
    return int(k)


@dataclass(frozen=True)
class Plan:
    """The validated numbers of one run, what every backend of `simulate.simulate` reads."""

    steps: int
    step: float
    output_every: int
    steps_per_noise: int
    noise: np.ndarray  # (M x 2n), M >= steps / steps_per_noise
    theta0: np.ndarray
    x0: np.ndarray
    t0: float
    label: str = "simulate"  # what the progress bar calls the run (the scenario's name)


def make_plan(
    cl: ClosedLoop,
    x0: np.ndarray,
    horizon: float,
    step: float,
    noise_samples: np.ndarray | None,
    theta0: np.ndarray | None,
    output_every: int,
    t0: float,
) -> Plan:
    """The run's numbers checked against the closed loop: whole numbers of steps per output
    and per noise period, the noise samples (drawn from the config when none are given and
    the noise is on), theta0 (default: the theta part of x0). Raises ValueError naming the
    bad argument."""
    config = cl.controller.config
    x0 = np.asarray(x0, dtype=float).ravel()
    if x0.size != cl.n_x:
        raise ValueError(f"x0 has {x0.size} entries: the closed loop's state has {cl.n_x}")
    if not np.all(np.isfinite(x0)):
        first = int(np.flatnonzero(~np.isfinite(x0))[0])
        raise ValueError(f"x0 has non-finite entries (first at index {first})")
    if not (_is_real(step) and math.isfinite(step) and step > 0):
        raise ValueError(f"step = {step!r}: must be a finite number > 0")
    if not (_is_real(horizon) and math.isfinite(horizon) and horizon > 0):
        raise ValueError(f"horizon = {horizon!r}: must be a finite number > 0")
    steps = _whole_ratio("horizon", horizon, step)
    if not (isinstance(output_every, int | np.integer) and output_every >= 1):
        raise ValueError(f"output_every = {output_every!r}: must be an integer >= 1")
    if steps % output_every:
        raise ValueError(
            f"output_every = {output_every}: must divide the number of steps ({steps})"
        )
    if noise_samples is None and not config.noise.enabled:
        # no noise: nothing is held, so the noise period does not constrain the step
        steps_per_noise = 1
        noise_samples = np.zeros((steps, 2 * config.n))
    else:
        steps_per_noise = _whole_ratio(
            "noise_period (config.noise.period)", config.noise.period, step
        )
        if noise_samples is None:
            noise_samples = make_noise_samples(config, horizon)
    needed = math.ceil(steps / steps_per_noise)
    noise = np.asarray(noise_samples, dtype=float)
    if noise.ndim != 2 or noise.shape[1] != 2 * config.n or noise.shape[0] < needed:
        raise ValueError(
            f"noise_samples has shape {noise.shape}: needs ({needed}, {2 * config.n}) or more "
            "rows (one row [n_p, n_v] per noise period)"
        )
    if not np.all(np.isfinite(noise)):
        raise ValueError("noise_samples has non-finite entries")
    if theta0 is None:
        theta0 = x0[cl.theta]
    theta0 = np.asarray(theta0, dtype=float).ravel()
    if theta0.size != cl.n_p or not np.all(np.isfinite(theta0)):
        raise ValueError(f"theta0: needs {cl.n_p} finite entries (got {theta0.size})")
    if not (_is_real(t0) and math.isfinite(t0)):
        raise ValueError(f"t0 = {t0!r}: must be a finite number")
    return Plan(
        steps, float(step), int(output_every), steps_per_noise, noise, theta0, x0, float(t0)
    )


@dataclass(frozen=True)
class TauRun:
    """What a run with tau's statistics gives `simulate`: records (7n x K-1), x_final,
    box_violation_max; tau of eq. 15 at every step's start reduced over each output period,
    tau_mean / tau_min / tau_max (n x K-1), and over the whole run, tau_tv (n,), the total
    variation sum_k |tau_k+1 - tau_k|; with every_step, tau_steps (n x steps)."""

    records: np.ndarray
    x_final: np.ndarray
    box_violation_max: float
    tau_mean: np.ndarray
    tau_min: np.ndarray
    tau_max: np.ndarray
    tau_tv: np.ndarray
    tau_steps: np.ndarray | None


class TauAccumulator:
    """tau's statistics from chunks of every step's tau (rows: steps, a whole number of
    output periods of `every` steps per chunk), without holding every step unless asked."""

    def __init__(self, n: int, every: int, every_step: bool) -> None:
        self.every, self.every_step = every, every_step
        self.parts: list[list[np.ndarray]] = [[], [], [], []]  # mean, min, max, steps
        self.tv = np.zeros(n)
        self.last: np.ndarray | None = None

    def add(self, taus: np.ndarray) -> None:
        """One chunk (steps x n)."""
        taus = np.asarray(taus, dtype=float)
        per = taus.reshape(-1, self.every, taus.shape[1])
        self.parts[0].append(per.mean(axis=1))
        self.parts[1].append(per.min(axis=1))
        self.parts[2].append(per.max(axis=1))
        if self.every_step:
            self.parts[3].append(taus.copy())
        joined = taus if self.last is None else np.vstack([self.last[None, :], taus])
        self.tv += np.abs(np.diff(joined, axis=0)).sum(axis=0)
        self.last = taus[-1].copy()

    def run(self, records: np.ndarray, x_final: np.ndarray, box_max: float) -> TauRun:
        """The TauRun of the chunks added so far."""
        mean, lo, hi = (np.vstack(p).T for p in self.parts[:3])
        steps = np.vstack(self.parts[3]).T if self.every_step else None
        return TauRun(records, x_final, box_max, mean, lo, hi, self.tv.copy(), steps)
