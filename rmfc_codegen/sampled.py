"""Sampled-data simulation: the plant in continuous time, the controller once per period.

This is how firmware runs the RMFC and what the embedded tests compare against (issue 4,
part 3). Over each sample period [t_k, t_k + Ts) the torque tau_k is held; the plant
(2n states, the derived dynamics plus the disturbance of config.disturbance) is integrated
by CasADi's CVODES with tau_k and t_k as parameters. The controller is one of
- `casadi_controller`: the sampled step `export.sampled_step` evaluated by CasADi's virtual
  machine, chunks of periods folded with `mapaccum` (the reference);
- `HostController`: the exported C package compiled for this machine and called through
  cffi (the host build reuses `rmfc_codegen.compile`'s cached cffi build).
Both see the same plant Function, so their trajectories differ only by the controller.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import casadi as ca
import numpy as np

from rmfc_codegen.config import RULE_BASES, RMFCConfig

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
    from rmfc_codegen.build import disturbance

    n = config.n
    x = ca.SX.sym("x", 2 * n)
    p = ca.SX.sym("p", n + 1)
    t = ca.SX.sym("t")
    q, qd, tau, t0 = x[:n], x[n:], p[:n], p[n]
    qdd = plant.forward(q, qd, tau + disturbance(qd, t0 + t, config.disturbance, n))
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
    from rmfc_codegen.export import initial_z, sampled_step

    n = controller.n
    step = sampled_step(controller, sample_time)
    xp, z = ca.MX.sym("xp", 2 * n), ca.MX.sym("z", step.size1_in(0))
    t, nz = ca.MX.sym("t"), ca.MX.sym("noise", 2 * n)
    z_next, tau = step(z, xp + nz, t, ca.DM(np.asarray(theta0, dtype=float)))
    xp_next = plant_fn(xp, ca.vertcat(tau, t))
    period = ca.Function("period", [xp, z, t, nz], [xp_next, z_next, tau])
    noise = np.zeros((periods, 2 * n)) if noise is None else np.asarray(noise, dtype=float)
    x, zk = np.asarray(x0, dtype=float), initial_z(controller, theta0)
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


# --- the exported package on this machine ------------------------------------------------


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
typedef {real} {prefix}_real;
typedef struct {{ const {prefix}_real *theta0; ...; }} {prefix}_params;
typedef struct {{ {prefix}_real z[...]; ...; }} {prefix}_state;
extern const {prefix}_params {prefix}_default_params;
int {prefix}_init({prefix}_state *state, const {prefix}_params *params);
int {prefix}_step({prefix}_state *state, const {prefix}_real qbar[], const {prefix}_real qdbar[],
    {prefix}_real t, {prefix}_real tau_out[]);
"""
    return HostSource(f"{prefix}_export", source.replace(include, header), cdef)


class HostController:
    """One exported controller, compiled for this machine and called through cffi."""

    def __init__(self, files: dict[str, str], prefix: str, cache: Path | None = None):
        from rmfc_codegen import compile as rc_compile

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

    def init(self, params: object = None) -> int:
        """NAME_init with `params` (None: the embedded defaults)."""
        return int(self._init(self.state, self.ffi.NULL if params is None else params))

    def step(self, t: float, qbar: np.ndarray, qdbar: np.ndarray) -> tuple[int, np.ndarray]:
        """NAME_step at time t; returns (status, tau as float64)."""
        for i in range(self.n):
            self._q[i] = float(qbar[i])
            self._qd[i] = float(qdbar[i])
        status = int(self._step(self.state, self._q, self._qd, float(t), self._tau))
        return status, np.array([self._tau[i] for i in range(self.n)], dtype=float)

    def as_step_fn(self) -> StepFn:
        """The controller as a `run` step function."""
        return lambda k, t, qbar, qdbar: self.step(t, qbar, qdbar)

    def state_bytes(self) -> bytes:
        """The whole NAME_state, byte for byte."""
        return bytes(self.ffi.buffer(self.state))

    def z(self) -> np.ndarray:
        """The controller state z = [qM; qdM; theta; vartheta]."""
        return np.frombuffer(self.ffi.buffer(self.state.z), dtype=self.dtype).astype(float)


def reference_trajectory(controller: object, periods: int, sample_time: float) -> np.ndarray:
    """qM at the sample instants ((periods + 1) x n): the controller's own reference model,
    advanced by the same RK4 step as the exported controller."""
    from rmfc_codegen.export import rk4_reference

    n = controller.n
    qm, qdm, t = ca.MX.sym("qM", n), ca.MX.sym("qdM", n), ca.MX.sym("t")
    qm1, qdm1 = rk4_reference(controller.reference, qm, qdm, t, sample_time)
    one = ca.Function("ref", [ca.vertcat(qm, qdm), t], [ca.vertcat(qm1, qdm1)])
    cfg = controller.config.reference
    s0 = np.r_[cfg.q0, cfg.qd0]
    ts = (np.arange(periods) * sample_time).reshape(1, -1)
    out = np.asarray(one.mapaccum("refs", periods, 1)(s0, ts))
    return np.vstack([s0[:n], out[:n].T])


# --- command line: rmfc sampled ------------------------------------------------------------


def add_commands(sub: argparse._SubParsersAction) -> None:
    """`rmfc sampled ARM.toml --horizon T [...]` (registered by export's CLI block)."""
    from rmfc_codegen import export

    p = sub.add_parser(
        "sampled",
        help="sampled-data closed loop: CVODES plant, controller once per sample period",
        description=__doc__.split("\n\n")[0],
    )
    p.add_argument("arm", help="arm file (.toml or .urdf) or shipped arm name of the plant")
    p.add_argument("--horizon", type=float, default=20.0, help="simulated time in s")
    p.add_argument("--controller", choices=("exported", "casadi"), default="exported")
    p.add_argument("--precision", choices=export.PRECISIONS, default="double")
    p.add_argument("--sample-time", type=float, default=export.DEFAULT_SAMPLE_TIME)
    p.add_argument("--rule-base", choices=RULE_BASES, default="grid")
    p.add_argument("--seed", type=int, default=export.DEFAULT_SEED)
    p.add_argument("--theta0", choices=export.THETA0_SOURCES, default="random")
    p.add_argument("--noise", action="store_true", help="measurement noise of config.noise")
    p.add_argument("--out", help="write t, q, qd, qM, tau, status as CSV here")
    p.set_defaults(func=cmd_sampled)


def cmd_sampled(args: argparse.Namespace) -> int:
    """Run the sampled-data loop, print the tracking error, optionally write a CSV."""
    from derive import ArmError, arm_path, derive_dynamics, load_any
    from rmfc_codegen import export
    from rmfc_codegen.build import build_controller
    from rmfc_codegen.cli import UserError

    options = export.validate_options(
        export.ExportOptions(
            prefix="rmfc_sampled",
            precision=args.precision,
            sample_time=args.sample_time,
            rule_base=args.rule_base,
            seed=args.seed,
            theta0=args.theta0,
        )
    )
    if not (np.isfinite(args.horizon) and 0 < args.horizon <= 1e4):
        raise UserError(f"--horizon: {args.horizon!r} s must be in (0, 1e4] s")
    if args.controller == "casadi" and args.precision != "double":
        raise UserError("--precision: the CasADi controller runs in double only")
    path = arm_path(args.arm)
    if not path.is_file():
        raise UserError(f"arm: no such file or shipped arm {args.arm!r}")
    try:
        arm = load_any(path)
    except ArmError as exc:
        raise UserError(str(exc)) from None
    config = export.config_for(arm, options)
    ts = float(options.sample_time)
    periods = max(1, round(args.horizon / ts))
    noise = None
    if args.noise:
        if abs(config.noise.period - ts) > 1e-12:
            raise UserError(
                f"--noise: the noise period {config.noise.period} s must equal --sample-time"
            )
        from rmfc_codegen.simulate import make_noise_samples

        noise = make_noise_samples(config, periods * ts)[:periods]
    controller = build_controller(config)
    plant = plant_integrator(derive_dynamics(arm), config, ts)
    x0 = np.r_[config.reference.q0, config.reference.qd0]
    if args.controller == "casadi":
        theta0 = export.make_theta0(arm, config, options)
        result = casadi_run(controller, plant, theta0, x0, periods, ts, noise)
    else:
        files = export.export_package(arm, path.name, options)
        host = HostController(files, options.prefix)
        host.init()
        result = run(plant, host.as_step_fn(), x0, periods, ts, noise)
    qm = reference_trajectory(controller, periods, ts)
    err = result.q - qm
    half = len(err) // 2
    print(f"{args.controller} controller ({options.precision}), Ts = {ts} s, {periods} periods")
    print(f"failed steps: {int(np.count_nonzero(result.status))}")
    for i in range(controller.n):
        rms = float(np.sqrt(np.mean(err[half:, i] ** 2)))
        print(
            f"joint {i + 1}: max |q - qM| {np.abs(err[:, i]).max():.4g} rad, "
            f"RMS over the second half {rms:.4g} rad"
        )
    if args.out:
        write_csv(Path(args.out), result, qm)
        print(f"wrote {args.out}")
    return 0


def write_csv(path: Path, result: SampledRun, qm: np.ndarray) -> None:
    """One row per sample instant; tau and status of the period that starts there."""
    n = result.q.shape[1]
    k = len(result.t)
    tau = np.vstack([result.tau, np.full((1, n), np.nan)])
    status = np.r_[result.status, -1]
    cols = [result.t[:, None], result.q, result.qd, qm, tau, status[:k, None]]
    names = (
        ["t"]
        + [f"q{i + 1}" for i in range(n)]
        + [f"qd{i + 1}" for i in range(n)]
        + [f"qM{i + 1}" for i in range(n)]
        + [f"tau{i + 1}" for i in range(n)]
        + ["status"]
    )
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savetxt(path, np.hstack(cols), delimiter=",", header=",".join(names), comments="")
