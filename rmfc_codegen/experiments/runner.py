"""The one experiment runner: `run(experiment) -> Result`, for every command.

Steps, the same for every experiment (module docstring of `experiments.experiment`):
1. derive the design model and the plant (disk-cached by `derive`);
2. theta0 from its source, on the design model only (nothing of the plant reaches the
   controller);
3. close the loop: continuous RK4 or ROS2 on a backend (`simulate.simulate`), or sampled, the
   exported step once per period against the CVODES plant (`experiments.sampled_loop`);
4. the metrics of summary.json (`experiments.metrics`).
Nothing is written here: `experiments.writer` writes a list of Results.
"""

from __future__ import annotations

import concurrent.futures
import multiprocessing
import os
import shutil
import sys
import time
from dataclasses import dataclass

import numpy as np

import derive
from rmfc_codegen import build, initialise, reference_numpy, simulate
from rmfc_codegen.design import random_theta0_in_box
from rmfc_codegen.errors import ExperimentError
from rmfc_codegen.experiments import metrics, perturb, sampled_loop
from rmfc_codegen.experiments.experiment import (
    OUTPUT_PERIOD,
    Continuous,
    Experiment,
    check_experiment,
)
from rmfc_codegen.initialise import FitReport


@dataclass(frozen=True)
class Result:
    """What one experiment gave: its trajectory (arrays), theta0, the summary.json object,
    the nominal fit's report (theta0 "nominal"), and its wall time in s."""

    experiment: Experiment
    trajectory: object  # simulate.Trajectory, its NumPy twin, or sampled_loop.SampledTrajectory
    theta0: np.ndarray
    summary: dict
    fit: FitReport | None
    seconds: float

    @property
    def scenario(self) -> str:
        """The run's name (the paper's scenario names for `rmfc paper`)."""
        return self.experiment.name


def default_backend() -> str:
    """The fastest continuous backend this installation offers: the compiled C driver when a
    C compiler is on the PATH (cffi calls it through the Python build tools), else CasADi's
    virtual machine (about ten times slower)."""
    if shutil.which(os.environ.get("CC", "cc")) or shutil.which("gcc"):
        return "driver"
    return "vm"


def initial_theta(experiment: Experiment, model: object) -> tuple[np.ndarray, FitReport | None]:
    """(theta0, fit report or None) of the experiment's theta0 source; `model` is the
    derived design model (the nominal fit's target, paper Remark 4)."""
    config, seed = experiment.config, experiment.seed
    if experiment.theta0 == "random":
        return initialise.random_theta0(config, seed), None
    if experiment.theta0 == "random-in-box":
        return random_theta0_in_box(config, seed), None
    theta0, fit = initialise.nominal_theta0(config, model, seed=seed)
    return np.asarray(theta0, dtype=float), fit


def output_every(step: float, horizon: float) -> int:
    """Steps between stored samples: OUTPUT_PERIOD / step where it tiles the run, else 1."""
    every = max(1, int(round(OUTPUT_PERIOD / step)))
    steps = int(round(horizon / step))
    return every if steps % every == 0 else 1


def run_continuous(experiment: Experiment, theta0: np.ndarray, plant: object,
                   progress: bool = False) -> object:
    """The closed loop in continuous time (eqs. 1-28 with the plant) by fixed steps of the
    loop's method (RK4 or ROS2; `plant` also enters ROS2's stiff Jacobian), with tau's
    statistics where the loop asks for them and the backend gives them."""
    e, loop = experiment, experiment.loop
    backend = loop.backend or default_backend()
    samples = simulate.make_noise_samples(e.config, e.horizon) if e.config.noise.enabled else None
    every = output_every(loop.step, e.horizon)
    if backend == "numpy":  # the independent reference as a whole backend (tests, benchmarks)
        cl = reference_numpy.make_closed_loop(e.config, plant, theta0)
        x0 = cl.initial_state(theta0)
        x0[: e.config.n] += e.offset
        return reference_numpy.simulate_numpy(cl, x0, e.horizon, loop.step,
                                              noise_samples=samples, output_every=every)
    # friction and armature make the plant a callable around derive's H, C qd and g
    plant = perturb.plant_with_terms(plant, perturb.joint_terms(loop, e.config.n))
    cl = build.build_closed_loop(e.config, plant)
    q0 = np.asarray(e.config.reference.q0, dtype=float) + e.offset
    x0 = build.initial_state(cl, theta0, q0=q0)
    # tau's statistics come with ROS2 and ETD2, and with RK4 where the driver records every step
    stats = loop.tau_stats and (loop.method != "rk4" or backend == "driver")
    return simulate.simulate(cl, x0, e.horizon, loop.step, noise_samples=samples, theta0=theta0,
                             backend=backend, output_every=every, progress=progress,
                             method=loop.method, plant=plant, tau_stats=stats,
                             label=e.name)


def run(experiment: Experiment, progress: bool = False) -> Result:
    """Run one experiment (module docstring); raises ExperimentError before any work if a
    field is out of its bounds."""
    e = check_experiment(experiment)
    start = time.perf_counter()
    model = derive.derive_dynamics(e.model)
    plant = model if e.plant == e.model else derive.derive_dynamics(e.plant)
    if progress and e.theta0 == "nominal":
        print(f"{e.name}: fitting theta0 to the nominal model (IPOPT) ...", file=sys.stderr,
              flush=True)
    theta0, fit = initial_theta(e, model)
    if isinstance(e.loop, Continuous):
        traj = run_continuous(e, theta0, plant, progress)
    else:
        traj = sampled_loop.run_sampled(e, theta0, plant)
    seconds = time.perf_counter() - start
    return Result(e, traj, theta0, metrics.summarise(e, traj), fit, seconds)


def _run_quietly(experiment: Experiment) -> Result:
    """`run` without a progress bar: the body of one worker process of `run_all`."""
    return run(experiment, progress=False)


def default_jobs() -> int:
    """Worker processes of `run_all` by default: one per core this process may use."""
    return max(1, len(os.sched_getaffinity(0)))


def run_all(experiments: list[Experiment], progress: bool = False,
            jobs: int = 1) -> list[Result]:
    """Every experiment, results in the given order (each validated before the first runs).

    jobs > 1 runs them in that many worker processes (spawned, so each starts from a clean
    interpreter; the compiled models come from the shared disk cache). Every run is
    deterministic and independent of the others, so the results are the same bytes as a
    serial run (tests/test_paper.py). With `progress`, a line on stderr names each run as it
    starts (serial, with its progress bar) or as it ends (parallel)."""
    for e in experiments:
        check_experiment(e)
    if isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1:
        raise ExperimentError(f"--jobs must be a positive integer, got {jobs!r}")
    total = len(experiments)
    jobs = min(jobs, total)
    if jobs == 1:
        results = []
        for i, e in enumerate(experiments):
            if progress:
                print(f"[{i + 1}/{total}] {e.name} ({e.horizon:g} s)", file=sys.stderr,
                      flush=True)
            results.append(run(e, progress))
        return results
    if progress:
        print(f"running {total} experiments in {jobs} processes", file=sys.stderr, flush=True)
    context = multiprocessing.get_context("spawn")
    with concurrent.futures.ProcessPoolExecutor(jobs, mp_context=context) as pool:
        futures = {pool.submit(_run_quietly, e): i for i, e in enumerate(experiments)}
        results: list[Result | None] = [None] * total
        for done, future in enumerate(concurrent.futures.as_completed(futures), 1):
            i = futures[future]
            results[i] = future.result()
            if progress:
                r = results[i]
                print(f"[{done}/{total}] {r.scenario} done in {r.seconds:.1f} s",
                      file=sys.stderr, flush=True)
    return [r for r in results if r is not None]
