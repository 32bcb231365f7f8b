"""Fixed-step simulation of the closed loop (`build.ClosedLoop`): `simulate`, which checks
the run (`run_plan.make_plan`), dispatches it to a backend (`BACKENDS`: "vm" here, the
compiled "integrator" and "driver" in `rmfc_codegen.backends`) and gathers the
`Trajectory`. Integration: classical RK4 of the closed loop's rhs (plant eq. 1, reference
eq. 3, control eq. 15, adaptation eqs. 24-28).

Backend "vm": a classical RK4 step built as a CasADi Function over `rhs`, accumulated
(`mapaccum`) over the steps between two output samples and again over the samples of a
chunk, so the whole horizon runs inside CasADi's virtual machine; Python only loops over
chunks (up to CHUNK_STEPS steps each) to update the progress bar (shown after 2 s).
Measurement noise is held over each noise period (config.noise.period, a whole multiple of
the step when noise is on), so it is constant within every step.

Output sample k is taken at t_k = k * output_every * step (k = 0..K-1, the last one at the
horizon): the state there, and tau, ghat as the controller computes them from that state
and the noise sample held at t_k (at the horizon: the next sample if given, else the last).
box_violation_max is the largest box violation over the initial state and the state after
every step.
"""

from __future__ import annotations

import weakref
from collections.abc import Callable
from dataclasses import dataclass, replace

import casadi as ca
import numpy as np
from tqdm import tqdm

from rmfc_codegen import stiff
from rmfc_codegen.backends import run_driver, run_driver_tau, run_integrator
from rmfc_codegen.build import ClosedLoop
from rmfc_codegen.run_plan import Plan, make_noise_samples, make_plan

__all__ = [
    "BACKENDS",
    "CHUNK_DOUBLES",
    "CHUNK_STEPS",
    "METHODS",
    "Plan",
    "Trajectory",
    "make_noise_samples",  # (rmfc_codegen.run_plan)
    "rk4_step",
    "simulate",
]

# Steps per chunk of the VM backend: large enough that Python's per-chunk cost (moving the
# state in and out) is negligible, small enough for a responsive progress bar.
CHUNK_STEPS = 250
# A chunk holds the state after each of its steps (mapaccum's output): cap that at 32 MB
# (n = 3 grid: 93 765 states -> 42 steps per chunk).
CHUNK_DOUBLES = 4_000_000


@dataclass(frozen=True, eq=False)
class Trajectory:
    """A simulated run, decimated by `output_every` (arrays K x n unless noted)."""

    t: np.ndarray  # (K,)
    q: np.ndarray
    qd: np.ndarray
    qM: np.ndarray
    qdM: np.ndarray
    tau: np.ndarray
    ghat: np.ndarray
    vartheta: np.ndarray
    box_violation_max: float
    theta_final: np.ndarray  # (n(2N+1),)
    x_final: np.ndarray  # (n_x,)
    # with tau's statistics (method "ros2" or "etd2", or tau_stats; else None): tau of eq. 15
    # over each output period [t_k, t_k+1) from every step's start, (K-1 x n): its mean, min
    # and max; its total variation over the run (n,); with tau_every_step, tau at every step
    # (steps x n)
    tau_mean: np.ndarray | None = None
    tau_min: np.ndarray | None = None
    tau_max: np.ndarray | None = None
    tau_tv: np.ndarray | None = None
    tau_steps: np.ndarray | None = None


# --- VM backend ----------------------------------------------------------------------------


def rk4_step(cl: ClosedLoop, step: float) -> ca.Function:
    """One classical RK4 step x(t) -> x(t + step) of rhs, noise held over the step."""
    x = ca.MX.sym("x", cl.n_x)
    t = ca.MX.sym("t")
    nz = ca.MX.sym("noise", cl.rhs.size1_in(2))
    p = ca.MX.sym("p", cl.n_p)
    h = step
    k1 = cl.rhs(x, t, nz, p)
    k2 = cl.rhs(x + (h / 2) * k1, t + h / 2, nz, p)
    k3 = cl.rhs(x + (h / 2) * k2, t + h / 2, nz, p)
    k4 = cl.rhs(x + h * k3, t + h, nz, p)
    x_next = x + (h / 6) * (k1 + 2 * k2 + 2 * k3 + k4)
    return ca.Function("rk4_step", [x, t, nz, p], [x_next], ["x", "t", "noise", "p"], ["x_next"])


def _record_fn(cl: ClosedLoop) -> ca.Function:
    """x, t, noise, p -> [q; qd; qM; qdM; vartheta; tau; ghat] at one output sample."""
    n = cl.controller.n
    x = ca.MX.sym("x", cl.n_x)
    t = ca.MX.sym("t")
    nz = ca.MX.sym("noise", 2 * n)
    p = ca.MX.sym("p", cl.n_p)
    y = cl.outputs(x, t, nz, p)
    rec = ca.vertcat(x[: 4 * n], x[cl.vartheta], y[: 2 * n])
    return ca.Function("record", [x, t, nz, p], [rec])


def _chunk_fn(cl: ClosedLoop, step: float, every: int, samples: int) -> ca.Function:
    """(xa, t_row, noise_cols, p) -> (xa_end, records) over `samples` output intervals of
    `every` steps; xa = [x; running max of box_violation]."""
    n_x, n = cl.n_x, cl.controller.n
    rk4 = rk4_step(cl, step)
    xa = ca.MX.sym("xa", n_x + 1)
    t = ca.MX.sym("t")
    nz = ca.MX.sym("noise", 2 * n)
    p = ca.MX.sym("p", cl.n_p)
    x_next = rk4(xa[:n_x], t, nz, p)
    acc = ca.Function(
        "rk4_acc", [xa, t, nz, p], [ca.vertcat(x_next, ca.fmax(xa[n_x], cl.box_violation(x_next)))]
    )
    # base -1 unrolls the accumulation into a flat chain of calls: for a few hundred steps
    # this builds ~10x faster than the default nested tower (base 10) and evaluates as fast;
    # a longer chain than CHUNK_DOUBLES allows keeps the tower (memory ~ base, not steps).
    flat = {"base": -1}
    long_chain = every * (n_x + 1) > CHUNK_DOUBLES
    inner = acc.mapaccum("steps", every, 1, {} if long_chain else flat) if every > 1 else acc
    t_row = ca.MX.sym("t_row", 1, every)
    nz_cols = ca.MX.sym("noise_cols", 2 * n, every)
    record = _record_fn(cl)
    xa_steps = inner(xa, t_row, nz_cols, p)
    interval = ca.Function(
        "interval",
        [xa, t_row, nz_cols, p],
        [xa_steps[:, -1], record(xa[:n_x], t_row[0], nz_cols[:, 0], p)],
    )
    many = interval.mapaccum("intervals", samples, 1, flat)
    t_all = ca.MX.sym("t_all", 1, every * samples)
    nz_all = ca.MX.sym("noise_all", 2 * n, every * samples)
    xa_all, rec_all = many(xa, t_all, nz_all, p)
    return ca.Function(
        "chunk",
        [xa, t_all, nz_all, p],
        [xa_all[:, -1], rec_all],
        ["xa", "t", "noise", "p"],
        ["xa_end", "records"],
    )


_CHUNK_CACHE: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _cached_chunk(cl: ClosedLoop, step: float, every: int, samples: int) -> ca.Function:
    per_loop = _CHUNK_CACHE.setdefault(cl, {})
    key = (step, every, samples)
    if key not in per_loop:
        per_loop[key] = _chunk_fn(cl, step, every, samples)
    return per_loop[key]


def _run_vm(cl: ClosedLoop, plan: Plan, progress: bool) -> tuple[np.ndarray, np.ndarray, float]:
    """Records (r x K-1 at the start of each output interval), x_final, box_violation_max."""
    every = plan.output_every
    intervals = plan.steps // every
    per_chunk = max(1, min(CHUNK_STEPS, CHUNK_DOUBLES // (cl.n_x + 1)) // every)
    xa = np.concatenate([plan.x0, [float(cl.box_violation(plan.x0))]])
    records = []
    done = 0
    with tqdm(
        total=plan.steps, unit="step", disable=not progress, delay=2.0, desc=f"{plan.label} (vm)"
    ) as bar:
        while done < intervals:
            count = min(per_chunk, intervals - done)
            chunk = _cached_chunk(cl, plan.step, every, count)
            k = np.arange(done * every, (done + count) * every)
            t_row = (plan.t0 + k * plan.step)[None, :]
            nz = plan.noise[k // plan.steps_per_noise].T
            xa_end, rec = chunk(xa, t_row, nz, plan.theta0)
            xa = np.asarray(xa_end).ravel()
            records.append(np.asarray(rec))
            done += count
            bar.update(count * every)
    return np.hstack(records), xa[:-1], float(xa[-1])


# A backend runs a validated plan: (closed_loop, plan, progress) -> (records, x_final, bv_max).
# "vm" is CasADi's virtual machine (above); the compiled ones (rmfc_codegen/backends.py) run
# the generated C through CasADi's RK4 integrator over casadi.external ("integrator") or the
# C driver loop ("driver").
BACKENDS: dict[str, Callable[[ClosedLoop, Plan, bool], tuple[np.ndarray, np.ndarray, float]]] = {
    "vm": _run_vm,
    "integrator": run_integrator,
    "driver": run_driver,
}
# Integration methods: classical RK4 (every backend above); ROS2, linearly implicit in the
# stiff tanh layer, and ETD2, exponential in it (rmfc_codegen.stiff: "vm", or each its own
# compiled loop for "driver").
METHODS = ("rk4", *stiff.METHODS)
_STIFF_BACKENDS = {"vm": stiff.run_vm, "driver": stiff.run_compiled}


def simulate(
    closed_loop: ClosedLoop,
    x0: np.ndarray,
    horizon: float,
    step: float,
    *,
    noise_samples: np.ndarray | None = None,
    theta0: np.ndarray | None = None,
    t0: float = 0.0,
    backend: str = "vm",
    output_every: int = 1,
    progress: bool = True,
    method: str = "rk4",
    plant: object | None = None,
    tau_every_step: bool = False,
    tau_stats: bool = False,
    label: str = "simulate",
) -> Trajectory:
    """Integrate the closed loop from x0 over [t0, t0 + horizon] with fixed steps of `method`.

    noise_samples: (M x 2n), row k = [n_p, n_v] held on t0 + [k P, (k+1) P),
    P = config.noise.period
    (a whole multiple of step); default: drawn from config.noise (seeded) when noise is
    enabled, zeros otherwise. theta0: the sigma-modification's anchor (rhs input p); default
    the theta part of x0. t0: start time (to continue a run from its x_final).
    method: one of METHODS; "ros2" and "etd2" need the closed loop's `plant` (its
    d qdd / d tau enters the stiff Jacobian) and always fill the Trajectory's tau statistics
    (tau_mean, tau_min, tau_max, tau_tv; tau_steps with `tau_every_step`); "rk4" fills them
    with `tau_stats` or `tau_every_step` on backend "driver" (one more [tau; ghat] evaluation
    per step). label:
    the run's name on the progress bar. Raises ValueError naming the bad argument.
    """
    if backend not in BACKENDS:
        raise ValueError(f"backend = {backend!r}: must be one of {sorted(BACKENDS)}")
    if method not in METHODS:
        raise ValueError(f"method = {method!r}: must be one of {', '.join(METHODS)}")
    cl = closed_loop
    plan = replace(make_plan(cl, x0, horizon, step, noise_samples, theta0, output_every, t0),
                   label=label)
    run = None
    if method in stiff.METHODS:
        if backend not in _STIFF_BACKENDS or plant is None:
            raise ValueError(f"method = {method!r} needs backend in {sorted(_STIFF_BACKENDS)} "
                             f"(got {backend!r}) and the plant (got {plant!r})")
        run = _STIFF_BACKENDS[backend](cl, plant, plan, tau_every_step, method=method)
    elif tau_stats or tau_every_step:
        if backend != "driver":
            raise ValueError(f"tau_stats with method 'rk4' needs backend 'driver' "
                             f"(got {backend!r})")
        run = run_driver_tau(cl, plan, tau_every_step, progress)
    extra: dict = {}
    if run is not None:
        records, x_final, bv_max = run.records, run.x_final, run.box_violation_max
        extra = {"tau_mean": run.tau_mean.T, "tau_min": run.tau_min.T,
                 "tau_max": run.tau_max.T, "tau_tv": run.tau_tv,
                 "tau_steps": None if run.tau_steps is None else run.tau_steps.T}
    else:
        records, x_final, bv_max = BACKENDS[backend](cl, plan, progress)
    last_noise = plan.noise[min(plan.steps // plan.steps_per_noise, plan.noise.shape[0] - 1)]
    final = np.asarray(
        _record_fn(cl)(x_final, plan.t0 + plan.steps * plan.step, last_noise, plan.theta0)
    ).ravel()
    rec = np.hstack([records, final[:, None]]).T  # K x r
    n = cl.controller.n
    t = plan.t0 + np.arange(rec.shape[0]) * (plan.output_every * plan.step)
    cols = [rec[:, k * n : (k + 1) * n] for k in range(7)]
    return Trajectory(
        t=t,
        q=cols[0],
        qd=cols[1],
        qM=cols[2],
        qdM=cols[3],
        vartheta=cols[4],
        tau=cols[5],
        ghat=cols[6],
        box_violation_max=bv_max,
        theta_final=x_final[cl.theta].copy(),
        x_final=x_final,
        **extra,
    )
