"""Sampled-data loops: the plant in continuous time, the controller once per period.

This is how firmware runs the RMFC. Over each sample period [t_k, t_k + Ts) the measurement
and the torque tau_k are held; the plant (2n states, the derived dynamics plus the
disturbance of eq. 32) is integrated by CasADi's CVODES with tau_k and t_k as parameters.
The controller is one of
- the exported C package compiled for this machine and called through cffi
  (`export.HostController`, the default: what runs on the robot);
- the same sampled step `export.sampled_step` by CasADi's virtual machine, chunks of periods
  folded with `mapaccum` (`casadi_run`, the reference of the export tests).
Both see the same plant Function, so their trajectories differ only by the controller.
`run_sampled` runs an `Experiment` whose loop is `Sampled`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import casadi as ca
import numpy as np

from rmfc_codegen import build, export, simulate
from rmfc_codegen.config import RMFCConfig
from rmfc_codegen.errors import ExperimentError
from rmfc_codegen.experiments.experiment import Experiment, Sampled

# CVODES tolerances of the plant: tight enough that the plant's own error (about 1e-8 rad
# over 20 s) is far below the torque chatter; both controllers share the plant Function, so
# the comparisons of the tests do not depend on them.
PLANT_RELTOL = 1e-8
PLANT_ABSTOL = 1e-10
CHUNK = 100  # periods folded per CasADi call: (state size x CHUNK) doubles of output


def plant_integrator(plant: object, config: RMFCConfig, sample_time: float) -> ca.Function:
    """CVODES over one period: plant(x0 = [q; qd], p = [tau; t0]) -> xf, tau held and the
    time t0 + t fed to the disturbance. `plant` is a derive.Dynamics (its `forward`).

    Returned as a two-input MX Function around the integrator: called from Python it costs
    about 240 us a period against 350 us for the integrator's own seven-input call."""
    n = config.n
    x = ca.SX.sym("x", 2 * n)
    p = ca.SX.sym("p", n + 1)
    t = ca.SX.sym("t")
    q, qd, tau, t0 = x[:n], x[n:], p[:n], p[n]
    qdd = plant.forward(q, qd, tau + build.disturbance(qd, t0 + t, config.disturbance, n))
    dae = {"x": x, "p": p, "t": t, "ode": ca.vertcat(qd, qdd)}
    opts = {"abstol": PLANT_ABSTOL, "reltol": PLANT_RELTOL}
    cvodes = ca.integrator("cvodes_plant", "cvodes", dae, 0.0, float(sample_time), opts)
    x0, p0 = ca.MX.sym("x0", 2 * n), ca.MX.sym("p", n + 1)
    xf = cvodes(x0=x0, p=p0)["xf"]
    return ca.Function("plant", [x0, p0], [xf], ["x0", "p"], ["xf"])


@dataclass(frozen=True)
class SampledRun:
    """A sampled-data run: t (K+1), plant q, qd (K+1 x n) at the sample instants, the torque
    tau (K x n) held over each period, the status of each step (K; 0 = ok)."""

    t: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    tau: np.ndarray
    status: np.ndarray


# A controller: (k, t_k, qbar, qdbar) -> (status, tau) for each period in order.
StepFn = Callable[[int, float, np.ndarray, np.ndarray], tuple[int, np.ndarray]]


def run(
    plant_fn: ca.Function,
    step: StepFn,
    x0: np.ndarray,
    periods: int,
    sample_time: float,
    noise: np.ndarray | None = None,
) -> SampledRun:
    """Close the loop over `periods` periods from plant state x0 = [q0; qd0]. `noise`
    (periods x 2n) is added to the measurement, sample k held over period k."""
    x = np.asarray(x0, dtype=float).copy()
    n = x.size // 2
    xs, taus, status = [x.copy()], np.zeros((periods, n)), np.zeros(periods, dtype=int)
    for k in range(periods):
        t = k * sample_time
        xbar = x if noise is None else x + noise[k]
        status[k], taus[k] = step(k, t, xbar[:n], xbar[n:])
        x = np.asarray(plant_fn(x, np.r_[taus[k], t])).ravel()
        xs.append(x)
    xs = np.array(xs)
    return SampledRun(np.arange(periods + 1) * sample_time, xs[:, :n], xs[:, n:], taus, status)


def casadi_run(
    controller: object,
    plant_fn: ca.Function,
    theta0: np.ndarray,
    x0: np.ndarray,
    periods: int,
    sample_time: float,
    noise: np.ndarray | None = None,
) -> SampledRun:
    """The reference run: the sampled step and the plant both inside CasADi's virtual
    machine, CHUNK periods per call (mapaccum), so that the 2.5k-entry controller state
    never crosses into Python per period."""
    n = controller.n
    step = export.sampled_step(controller, sample_time)
    xp, z = ca.MX.sym("xp", 2 * n), ca.MX.sym("z", step.size1_in(0))
    t, nz = ca.MX.sym("t"), ca.MX.sym("noise", 2 * n)
    z_next, tau = step(z, xp + nz, t, ca.DM(np.asarray(theta0, dtype=float)))
    xp_next = plant_fn(xp, ca.vertcat(tau, t))
    period = ca.Function("period", [xp, z, t, nz], [xp_next, z_next, tau])
    noise = np.zeros((periods, 2 * n)) if noise is None else np.asarray(noise, dtype=float)
    x, zk = np.asarray(x0, dtype=float), export.initial_z(controller, theta0)
    xs, taus = [x], []
    folded: dict[int, ca.Function] = {}
    for start in range(0, periods, CHUNK):
        m = min(CHUNK, periods - start)
        if m not in folded:
            folded[m] = period.mapaccum("chunk", m, 2)
        ts = (start + np.arange(m)) * sample_time
        xo, zo, to = folded[m](x, zk, ts.reshape(1, -1), noise[start : start + m].T)
        xo = np.asarray(xo)
        xs.extend(xo.T)
        taus.extend(np.asarray(to).T)
        x, zk = xo[:, -1], np.asarray(zo)[:, -1]
    xs = np.array(xs)
    return SampledRun(
        np.arange(periods + 1) * sample_time,
        xs[:, :n],
        xs[:, n:],
        np.array(taus),
        np.zeros(periods, dtype=int),
    )


def reference_trajectory(controller: object, periods: int, sample_time: float) -> np.ndarray:
    """qM at the sample instants ((periods + 1) x n): the controller's own reference model,
    advanced by the same RK4 step as the exported controller."""
    n = controller.n
    qm, qdm, t = ca.MX.sym("qM", n), ca.MX.sym("qdM", n), ca.MX.sym("t")
    qm1, qdm1 = export.rk4_reference(controller.reference, qm, qdm, t, sample_time)
    one = ca.Function("ref", [ca.vertcat(qm, qdm), t], [ca.vertcat(qm1, qdm1)])
    cfg = controller.config.reference
    s0 = np.r_[cfg.q0, cfg.qd0]
    ts = (np.arange(periods) * sample_time).reshape(1, -1)
    out = np.asarray(one.mapaccum("refs", periods, 1)(s0, ts))
    return np.vstack([s0[:n], out[:n].T])




@dataclass(frozen=True)
class SampledTrajectory:
    """A sampled run as the writer stores it: t, q, qd, qM at the K + 1 sample instants
    (K + 1 x n), tau held over each of the K periods (K x n), and each step's status (K;
    0 = ok)."""

    t: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    qM: np.ndarray  # noqa: N815 - paper name
    tau: np.ndarray
    status: np.ndarray


EXPORTED_PREFIX = "rmfc_sampled"  # C prefix of the package compiled for the host


def run_sampled(experiment: Experiment, theta0: np.ndarray, plant: object) -> SampledTrajectory:
    """The sampled-data loop of `experiment` (loop `Sampled`) against `plant` (a derived
    model), from q(0) = q_M(0) + offset at rest; theta0 is the controller's (the exported
    package embeds the same one, from the same source and seed)."""
    e, loop = experiment, experiment.loop
    assert isinstance(loop, Sampled)
    if e.theta0 not in export.THETA0_SOURCES:
        raise ExperimentError(f"--theta0 = {e.theta0!r}: a sampled loop takes one of "
                              f"{', '.join(export.THETA0_SOURCES)}")
    config, ts = e.config, float(loop.sample_time)
    periods = max(1, round(e.horizon / ts))
    noise = None
    if config.noise.enabled:
        noise = simulate.make_noise_samples(config, periods * ts)[:periods]
    controller = build.build_controller(config)
    plant_fn = plant_integrator(plant, config, ts)
    x0 = np.r_[np.asarray(config.reference.q0) + e.offset, config.reference.qd0]
    if loop.controller == "casadi":
        result = casadi_run(controller, plant_fn, theta0, x0, periods, ts, noise)
    else:
        options = export.validate_options(export.ExportOptions(
            prefix=EXPORTED_PREFIX, precision=loop.precision, sample_time=ts,
            rule_base=config.rule_base, seed=e.seed, theta0=e.theta0))
        files = export.export_package(e.model, f"{e.model.name}.toml", options)
        host = export.HostController(files, options.prefix)
        host.init()
        result = run(plant_fn, host.as_step_fn(), x0, periods, ts, noise)
    qm = reference_trajectory(controller, periods, ts)
    return SampledTrajectory(result.t, result.q, result.qd, qm, result.tau, result.status)
