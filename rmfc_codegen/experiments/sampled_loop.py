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
With ``plant_engine = "pinocchio"`` the plant is Pinocchio's forward dynamics (ABA) of the
plant arm's URDF instead (`pinocchio_plant`: classical RK4, PINOCCHIO_SUBSTEPS steps a
period, the disturbance added to tau as above), so the controller is checked against
dynamics that derive did not produce.
`run_sampled` runs an `Experiment` whose loop is `Sampled`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import casadi as ca
import numpy as np

import derive
from derive.pinocchio_model import PinocchioArm
from rmfc_codegen import build, discrete, export, simulate
from rmfc_codegen.config import RMFCConfig
from rmfc_codegen.controller import box_violation
from rmfc_codegen.errors import ExperimentError
from rmfc_codegen.experiments import c_loop, sensors
from rmfc_codegen.experiments.c_loop import SampledRun
from rmfc_codegen.experiments.experiment import (
    Experiment,
    Sampled,
    discretisation_of,
    plant_solver_of,
    sliding_time_of,
)
from rmfc_codegen.experiments.perturb import JointTerms, joint_terms, plant_acceleration

# CVODES tolerances of the plant: tight enough that the plant's own error (about 1e-8 rad
# over 20 s) is far below the torque chatter; both controllers share the plant Function, so
# the comparisons of the tests do not depend on them.
PLANT_RELTOL = 1e-8
PLANT_ABSTOL = 1e-10
# RK4 steps per sample period of the Pinocchio plant: at Ts = 1 ms a step of 0.1 ms, whose
# local error (h^5 times the fifth derivative) is far below CVODES's tolerances above.
PINOCCHIO_SUBSTEPS = 10
CHUNK = 100  # periods folded per CasADi call: (state size x CHUNK) doubles of output


def plant_integrator(plant: object, config: RMFCConfig, sample_time: float,
                     terms: JointTerms | None = None) -> ca.Function:
    """CVODES over one period: plant(x0 = [q; qd], p = [tau; t0]) -> xf, tau held and the
    time t0 + t fed to the disturbance. `plant` is a derive.Dynamics (its `forward`), with
    friction and armature `terms` where given (`perturb.plant_acceleration`).

    Returned as a two-input MX Function around the integrator: called from Python it costs
    about 240 us a period against 350 us for the integrator's own seven-input call."""
    n = config.n
    x = ca.SX.sym("x", 2 * n)
    p = ca.SX.sym("p", n + 1)
    t = ca.SX.sym("t")
    q, qd, tau, t0 = x[:n], x[n:], p[:n], p[n]
    qdd = plant_acceleration(plant, q, qd, tau + build.disturbance(qd, t0 + t,
                                                                  config.disturbance, n), terms)
    dae = {"x": x, "p": p, "t": t, "ode": ca.vertcat(qd, qdd)}
    opts = {"abstol": PLANT_ABSTOL, "reltol": PLANT_RELTOL}
    cvodes = ca.integrator("cvodes_plant", "cvodes", dae, 0.0, float(sample_time), opts)
    x0, p0 = ca.MX.sym("x0", 2 * n), ca.MX.sym("p", n + 1)
    xf = cvodes(x0=x0, p=p0)["xf"]
    return ca.Function("plant", [x0, p0], [xf], ["x0", "p"], ["xf"])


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


@dataclass(frozen=True)
class Devices:
    """What stands between the plant and the controller (issue 11, item 2): the
    discretisation of the step (`rmfc_codegen.discrete`), the effort limits (None: none),
    encoder counts per revolution (None: exact) and the delay in samples
    (`experiments.sensors`)."""

    discretisation: str = "explicit"
    effort: np.ndarray | None = None
    quantisation: int | None = None
    delay: int = 0
    coupling: float = 1.0  # the design model's `discrete.coupling_factor` (implicit)


def casadi_run(
    controller: object,
    plant_fn: ca.Function,
    theta0: np.ndarray,
    x0: np.ndarray,
    periods: int,
    sample_time: float,
    noise: np.ndarray | None = None,
    devices: Devices = Devices(),
) -> SampledRun:
    """The reference run: the step of `discrete.discrete_step` (explicit: the exported
    step's mathematics bit for bit), the sensors and the plant all inside CasADi's virtual
    machine, CHUNK periods per call (mapaccum), so that the 2.5k-entry controller state
    never crosses into Python per period. Also returns vartheta at every instant, ghat and
    the box violation of each step (the controller's own state)."""
    n, dev = controller.n, devices
    step = discrete.discrete_step(controller, sample_time, dev.discretisation, dev.effort,
                                  dev.coupling)
    n_s = sensors.sensor_size(n, dev.quantisation, dev.delay)
    xp, z = ca.MX.sym("xp", 2 * n), ca.MX.sym("z", step.size1_in(0))
    sens, t, nz = ca.MX.sym("sensor", n_s), ca.MX.sym("t"), ca.MX.sym("noise", 2 * n)
    xbar, sens_meas = sensors.measure(xp[:n], xp[n:], nz, sens, dev.quantisation, sample_time)
    z_next, tau = step(z, xbar, t, ca.DM(np.asarray(theta0, dtype=float)))
    applied, fifo = sensors.delayed(tau, sens, dev.quantisation, dev.delay)
    xp_next = plant_fn(xp, ca.vertcat(applied, t))
    n_th = n * controller.n_theta
    vt = slice(2 * n + n_th, 3 * n + n_th)  # vartheta in z
    extra = ca.vertcat(controller.ghat(xbar, z[2 * n: 2 * n + n_th]),
                       box_violation(z_next[2 * n: 2 * n + n_th], z_next[vt],
                                     controller.config.adaptation, n, controller.rules))
    period = ca.Function("period", [xp, z, sens, t, nz],
                         [xp_next, z_next, ca.vertcat(sens_meas, fifo), applied, extra])
    noise = np.zeros((periods, 2 * n)) if noise is None else np.asarray(noise, dtype=float)
    x = np.asarray(x0, dtype=float)
    zk = discrete.initial_z(controller, theta0, dev.discretisation)
    sk = sensors.initial_sensor_state(x[:n], dev.quantisation, dev.delay)
    xs, varthetas, taus, extras = [x], [zk[vt]], [], []
    folded: dict[int, ca.Function] = {}
    for start in range(0, periods, CHUNK):
        m = min(CHUNK, periods - start)
        if m not in folded:
            folded[m] = period.mapaccum("chunk", m, 3)
        ts = (start + np.arange(m)) * sample_time
        xo, zo, so, to, eo = folded[m](x, zk, sk, ts.reshape(1, -1), noise[start: start + m].T)
        xo, zo = np.asarray(xo), np.asarray(zo)
        # copies, not views: a view of zo would keep the chunk's whole controller state
        # (2.5k reals per period) alive, 20 GB over a 1 000 s run at 1 kHz
        xs.extend(xo.T.copy())
        varthetas.extend(zo[vt].T.copy())
        taus.extend(np.asarray(to).T.copy())
        extras.extend(np.asarray(eo).T.copy())
        x, zk, sk = xo[:, -1], zo[:, -1], np.asarray(so)[:, -1]
    xs, extras = np.array(xs), np.array(extras)
    return SampledRun(
        np.arange(periods + 1) * sample_time, xs[:, :n], xs[:, n:], np.array(taus),
        np.zeros(periods, dtype=int), vartheta=np.array(varthetas), ghat=extras[:, :n],
        box_violation=extras[:, n])


def reference_trajectory(controller: object, periods: int, sample_time: float,
                         velocities: bool = False) -> np.ndarray:
    """qM at the sample instants ((periods + 1) x n; with `velocities` [qM, qdM], (periods +
    1) x 2n): the controller's own reference model, advanced by the same RK4 step as the
    exported controller."""
    n = controller.n
    qm, qdm, t = ca.MX.sym("qM", n), ca.MX.sym("qdM", n), ca.MX.sym("t")
    qm1, qdm1 = export.rk4_reference(controller.reference, qm, qdm, t, sample_time)
    one = ca.Function("ref", [ca.vertcat(qm, qdm), t], [ca.vertcat(qm1, qdm1)])
    cfg = controller.config.reference
    s0 = np.r_[cfg.q0, cfg.qd0]
    ts = (np.arange(periods) * sample_time).reshape(1, -1)
    out = np.asarray(one.mapaccum("refs", periods, 1)(s0, ts))
    return np.vstack([s0, out.T]) if velocities else np.vstack([s0[:n], out[:n].T])




class PlantCallback(ca.Callback):
    """A Python plant step f(x0 [2n], p = [tau; t0] [n + 1]) -> xf [2n] as a CasADi Function,
    so that `casadi_run` folds it into its chunks like the CVODES plant (CasADi wraps a
    Python function only through a Callback subclass). Keep the object alive while the
    Function is used: CasADi holds no reference to it."""

    def __init__(self, step: Callable, n: int) -> None:
        ca.Callback.__init__(self)
        self.step, self.n = step, n
        self.construct("python_plant", {})

    def get_n_in(self) -> int:
        return 2

    def get_n_out(self) -> int:
        return 1

    def get_sparsity_in(self, i: int) -> ca.Sparsity:
        return ca.Sparsity.dense(2 * self.n if i == 0 else self.n + 1, 1)

    def get_sparsity_out(self, i: int) -> ca.Sparsity:
        return ca.Sparsity.dense(2 * self.n, 1)

    def eval(self, arg: list) -> list:
        return [ca.DM(self.step(arg[0], arg[1]))]


def pinocchio_plant(plant: object, config: RMFCConfig, sample_time: float,
                    substeps: int = PINOCCHIO_SUBSTEPS) -> Callable:
    """One period of the plant by Pinocchio: f(x0 = [q; qd], p = [tau; t0]) -> xf, with
    qdd = ABA(q, qd, tau + disturbance(qd, t)) of `plant.arm` (a derive.Dynamics' arm, through
    its URDF) and classical RK4 of `substeps` steps; the same call as `plant_integrator`
    (wrap it in `PlantCallback` where a CasADi Function is needed)."""
    reference = PinocchioArm.from_arm(plant.arm)
    n = plant.n
    qd_s, t_s = ca.SX.sym("qd", n), ca.SX.sym("t")
    disturbance = ca.Function("disturbance", [qd_s, t_s],
                              [build.disturbance(qd_s, t_s, config.disturbance, n)])
    h = float(sample_time) / substeps

    def rate(x: np.ndarray, tau: np.ndarray, t: float) -> np.ndarray:
        q, qd = x[:n], x[n:]
        extra = np.asarray(disturbance(qd, t)).ravel()
        return np.r_[qd, reference.forward_dynamics(q, qd, tau + extra)]

    def step(x0: object, p: object) -> np.ndarray:
        p = np.asarray(p, float).ravel()
        return rk4_period(rate, np.asarray(x0, float).ravel(), p[:n], float(p[n]), h,
                          substeps)

    return step


def rk4_period(rate: Callable, x: np.ndarray, tau: np.ndarray, t0: float, h: float,
               substeps: int) -> np.ndarray:
    """`substeps` classical RK4 steps of h from t0 of x' = rate(x, tau, t), tau held: one
    sample period of a plant in NumPy (step k starts at t0 + k h)."""
    for k in range(substeps):
        t = t0 + k * h
        k1 = rate(x, tau, t)
        k2 = rate(x + 0.5 * h * k1, tau, t + 0.5 * h)
        k3 = rate(x + 0.5 * h * k2, tau, t + 0.5 * h)
        k4 = rate(x + h * k3, tau, t + h)
        x = x + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)
    return x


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
    qdM: np.ndarray | None = None  # noqa: N815 - paper name; K + 1 x n
    # the CasADi controller's own state (None for the exported C): vartheta at the K + 1
    # instants, ghat and the largest box violation over the K steps
    vartheta: np.ndarray | None = None
    ghat: np.ndarray | None = None
    box_violation_max: float | None = None
    effort: np.ndarray | None = None  # the limits tau was clamped to (None: no clamp)


def design_coupling(controller: object, model_arm: object) -> float:
    """`discrete.design_coupling` of the design model (never the plant)."""
    return discrete.design_coupling(controller, derive.derive_dynamics(model_arm).H)


def effort_limits(loop: Sampled, plant_arm: object) -> np.ndarray | None:
    """The limits tau is clamped to: `loop.effort`, else the plant arm's `effort` fields
    when every joint has one; None when `effort_clamp` is off or no limit is known."""
    if not loop.effort_clamp:
        return None
    if loop.effort is not None:
        return np.asarray(loop.effort, dtype=float)
    limits = [getattr(link, "effort", None) for link in plant_arm.links]
    return None if any(v is None for v in limits) else np.asarray(limits, dtype=float)


def clamped_step_fn(step: StepFn, effort: np.ndarray | None) -> StepFn:
    """`step` with its torque clamped to [-effort, effort] after it (no anti-windup: for a
    controller that clamps nothing itself; the exported C clamps in its step since issue
    11, `export_c_step_fn`)."""
    if effort is None:
        return step

    def clamped(k: int, t: float, qbar: np.ndarray, qdbar: np.ndarray) -> tuple[int, np.ndarray]:
        status, tau = step(k, t, qbar, qdbar)
        return status, np.clip(tau, -effort, effort)

    return clamped


def export_c_step_fn(host: export.HostController) -> StepFn:
    """The exported controller's step with the NAME_SATURATED flag taken off its status (a
    clamped step is a committed one, 0 in `SampledRun.status`; the saturation is in tau and
    `HostController.saturated_counts`)."""
    step = host.as_step_fn()
    flag = int(getattr(host.lib, f"{host.prefix.upper()}_SATURATED"))

    def unflagged(k: int, t: float, qbar: np.ndarray, qdbar: np.ndarray) -> tuple[int, np.ndarray]:
        status, tau = step(k, t, qbar, qdbar)
        return status & ~flag, tau

    return unflagged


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
    terms = joint_terms(loop, config.n)
    solver = plant_solver_of(loop)
    # the exported controller with the derive plant at a fixed step: the whole loop in C
    in_c = loop.controller == "exported" and loop.plant_engine == "derive" and solver == "rk4"
    if loop.plant_engine == "pinocchio":
        plant_fn = pinocchio_plant(plant, config, ts)
        if loop.controller == "casadi":
            plant_fn = PlantCallback(plant_fn, config.n)  # alive until this function returns
    elif solver == "rk4":
        plant_fn = None if in_c else c_loop.plant_rk4(plant, config, ts, terms=terms)
    else:
        plant_fn = plant_integrator(plant, config, ts, terms)
    x0 = np.r_[np.asarray(config.reference.q0) + e.offset, config.reference.qd0]
    effort = effort_limits(loop, e.plant)
    scheme = discretisation_of(loop)
    if loop.controller == "casadi":
        coupling = 1.0
        if scheme == "implicit":
            coupling = design_coupling(controller, e.model) * discrete.lag_factor(
                loop.delay, sensors.VELOCITY_FILTER_TIME / ts if loop.quantisation else 0.0,
                discrete.sliding_samples(sliding_time_of(loop, config), ts))
        devices = Devices(scheme, effort, loop.quantisation, loop.delay, coupling)
        result = casadi_run(controller, plant_fn, theta0, x0, periods, ts, noise, devices)
    else:
        options = export.validate_options(export.ExportOptions(
            prefix=EXPORTED_PREFIX, precision=loop.precision, sample_time=ts,
            rule_base=config.rule_base, seed=e.seed, theta0=e.theta0, discretisation=scheme,
            effort=None if effort is None else tuple(float(v) for v in effort),
            effort_clamp=effort is not None,
            vartheta_leak=config.adaptation.vartheta_leak,
            sliding_time=sliding_time_of(loop, config),
            omega_min=config.adaptation.omega_min))
        # the runner's theta0 is the package's (same source, seed and design model): reuse
        # it; the package's rho is the design model's (`export.step_coupling`), as above;
        # the package clamps tau itself (its SATURATED flag is not a failure)
        if in_c:
            # the box of eqs. 25-28 itself (the step clamps into it widened by eps_theta)
            result = c_loop.run_c_loop(c_loop.exported_c_loop(
                e.model, options, theta0, plant, config, terms=terms), x0, periods, ts, noise,
                box=discrete.parameter_box(controller))
        else:
            files = c_loop.cached_package(e.model, f"{e.model.name}.toml", options, theta0)
            host = export.HostController(files, options.prefix)
            host.init()
            result = run(plant_fn, export_c_step_fn(host), x0, periods, ts, noise)
    ref = reference_trajectory(controller, periods, ts, velocities=True)
    n = controller.n
    bv = None if result.box_violation is None else float(np.max(result.box_violation))
    return SampledTrajectory(result.t, result.q, result.qd, ref[:, :n], result.tau,
                             result.status, qdM=ref[:, n:], vartheta=result.vartheta,
                             ghat=result.ghat, box_violation_max=bv, effort=effort)
