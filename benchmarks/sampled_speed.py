"""Sampled-data loop speed: the exported C step once per period plus the plant between
samples, 20 s at 1 kHz of the paper arm (grid) and of ur5_like (per-joint rule base).

    python3 benchmarks/sampled_speed.py [--horizon 20] [--sample-time 1e-3] [--substeps N]

Side by side in one process, per arm:
  (a) project     `runner.run(presets.sampled_experiment(arm, controller="exported", ...))`:
                  the whole run (derivation and export from the caches, theta0, the loop,
                  the reference trajectory, metrics)
  (b) breakdown   the same loop (`sampled_loop.run`: `export.HostController` step + the
                  CVODES plant Function of `sampled_loop.plant_integrator`, one Python call
                  each a period), its two calls timed separately
  (c) numpy       the same exported step, the plant by classical RK4 in NumPy (`--substeps`
                  steps a period) of `Dynamics.forward_dynamics` plus the disturbance
  (d) rk4 VM      the same exported step, the plant by one CasADi SX Function of the same RK4
                  (expanded, `--substeps` steps a period) called from Python each period
  (e) C loop      the exported package, (d)'s RK4 generated as C by CasADi and a 20-line loop
                  (LOOP_C) in one cffi library: one call for the whole run, no Python per
                  period (the same torques as (d), checked)
The controller is the package the export embeds (theta0 random, its seed); no noise. The plant
of (c) and (d) is checked against (b)'s CVODES plant over one period from the same states
and torques (`plant_gap`).
Wall-clock seconds; the last line is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
import time
from pathlib import Path

sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).parent.resolve()]

import casadi as ca  # noqa: E402
import numpy as np  # noqa: E402

import derive  # noqa: E402
from rmfc_codegen import export  # noqa: E402
from rmfc_codegen.experiments import presets, runner, sampled_loop  # noqa: E402

TARGET_6DOF_S = 2.0  # issue 13: 20 s of the 6-DOF arm at 1 kHz in under 2 s of wall time


def _disturbance_np(config):
    """Delta(qd, t) of eq. 32 in NumPy (laws.disturbance's formula)."""
    dist = config.disturbance
    if not dist.enabled:
        return lambda qd, t: 0.0
    gain = np.asarray(dist.velocity_gain, float)
    amp = np.asarray(dist.time_amplitude, float)
    return lambda qd, t: gain @ np.sin(qd) + amp * np.sin(dist.time_frequency * t)


def numpy_plant(plant, config, ts: float, substeps: int):
    """One period of classical RK4 in NumPy: f(x, [tau; t0]) -> x, as plant_integrator's."""
    n, h, delta = plant.n, ts / substeps, _disturbance_np(config)

    def rate(x, tau, t):
        return np.r_[x[n:], plant.forward_dynamics(x[:n], x[n:], tau + delta(x[n:], t))]

    def step(x, p):
        x, p = np.asarray(x, float), np.asarray(p, float)
        tau, t0 = p[:n], float(p[n])
        for k in range(substeps):
            t, ks = t0 + k * h, []
            for c in (0.0, 0.5, 0.5, 1.0):  # the classical tableau: stage i at x + c_i h k_i-1
                ks.append(rate(x + c * h * ks[-1] if ks else x, tau, t + c * h))
            x = x + (h / 6.0) * (ks[0] + 2.0 * ks[1] + 2.0 * ks[2] + ks[3])
        return x

    return step


def casadi_rk4_plant(plant, config, ts: float, substeps: int) -> ca.Function:
    """The same RK4 as one SX Function f(x, [tau; t0]) -> x (CasADi's VM; no CVODES)."""
    from rmfc_codegen import build

    n, h = plant.n, ts / substeps
    x0, p = ca.SX.sym("x", 2 * n), ca.SX.sym("p", n + 1)
    tau, t0 = p[:n], p[n]

    def rate(x, t):
        qd = x[n:]
        return ca.vertcat(qd, plant.forward(x[:n], qd, tau + build.disturbance(
            qd, t, config.disturbance, n)))

    x = x0
    for k in range(substeps):
        t = t0 + k * h
        k1 = rate(x, t)
        k2 = rate(x + 0.5 * h * k1, t + 0.5 * h)
        k3 = rate(x + 0.5 * h * k2, t + 0.5 * h)
        k4 = rate(x + h * k3, t + h)
        x = x + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)
    return ca.Function("rk4_plant", [x0, p], [x]).expand()


def plant_gap(plant_fn, res, ts: float, samples: int = 200) -> float:
    """Largest |state difference| after one period of `plant_fn` against the CVODES plant of
    `res` (its recorded x_k, tau_k -> x_k+1) at `samples` periods spread over the run (the
    closed loop itself amplifies any difference, so trajectories are not compared)."""
    x = np.c_[res.q, res.qd]
    ks = np.unique(np.linspace(0, len(res.tau) - 1, samples).astype(int))
    return max(float(np.max(np.abs(np.asarray(plant_fn(x[k], np.r_[res.tau[k], k * ts]))
                                   .ravel() - x[k + 1]))) for k in ks)


LOOP_C = """
/* The whole sampled loop in C: the exported step, then RK4 of the plant over the period
   (CasADi-generated), PERIODS times; xs: (periods + 1) x 2n states, taus: periods x n. */
int sampled_c_loop(PREFIX_state *st, double *x, long periods, double ts, double *xs,
                   double *taus) {
  const double *arg[SZ_ARG];
  double *res[SZ_RES], w[SZ_W], p[N + 1], xn[2 * N];
  long long iw[SZ_IW];
  long k;
  int i, status = 0;
  for (i = 0; i < 2 * N; ++i) xs[i] = x[i];
  for (k = 0; k < periods; ++k) {
    st->k = (unsigned long long)k;
    status |= PREFIX_step(st, x, x + N, p);
    p[N] = k * ts;
    for (i = 0; i < N; ++i) taus[k * N + i] = p[i];
    arg[0] = x; arg[1] = p; res[0] = xn;
    if (rk4_plant(arg, res, iw, w, 0)) return -1;
    for (i = 0; i < 2 * N; ++i) xs[(k + 1) * 2 * N + i] = x[i] = xn[i];
  }
  return status;
}
"""


def c_loop(files: dict[str, str], prefix: str, rk4: ca.Function, n: int):
    """(e): one cffi library holding the exported package, the CasADi-generated RK4 plant
    (its `casadi_` names renamed apart from the package's) and LOOP_C."""
    from rmfc_codegen import compile as rc_compile
    from rmfc_codegen.export import host

    hs = host.host_source(files, prefix)
    cg = ca.CodeGenerator("rk4_plant", {"casadi_int": "long long", "with_header": False})
    cg.add(rk4)
    plant_c = re.sub(r"\bcasadi_", "plant_casadi_", cg.dump())
    loop = LOOP_C.replace("PREFIX", prefix)
    for k, v in (("SZ_ARG", rk4.sz_arg()), ("SZ_RES", rk4.sz_res()), ("SZ_IW", max(1, rk4.sz_iw())),
                 ("SZ_W", max(1, rk4.sz_w())), ("N", n)):
        loop = re.sub(rf"\b{k}\b", str(v), loop)
    cdef = hs.cdef + (f"int sampled_c_loop({prefix}_state *st, double *x, long periods, "
                      "double ts, double *xs, double *taus);")
    return rc_compile.compile_library(hs.source + "\n" + plant_c + "\n" + loop, cdef,
                                      name="rmfc_sampled_c_loop",
                                      flags=rc_compile.simulation_flags())


def run_c_loop(lib, prefix: str, x0: np.ndarray, periods: int, ts: float, n: int):
    """(wall s, states (periods + 1) x 2n, torques periods x n) of one `sampled_c_loop`."""
    ffi, c = lib.ffi, lib.lib
    state = ffi.new(f"{prefix}_state *")
    getattr(c, f"{prefix}_init")(state, ffi.NULL)
    x = np.array(x0, float)
    xs, taus = np.empty((periods + 1, 2 * n)), np.empty((periods, n))
    t0 = time.perf_counter()
    status = c.sampled_c_loop(state, ffi.from_buffer("double[]", x), periods, ts,
                              ffi.from_buffer("double[]", xs), ffi.from_buffer("double[]", taus))
    wall = time.perf_counter() - t0
    if status < 0:
        raise RuntimeError("the generated plant failed")
    return wall, xs, taus


class Clock:
    """A callable wrapped to add its wall time to `seconds`."""

    def __init__(self, fn) -> None:
        self.fn, self.seconds, self.calls = fn, 0.0, 0

    def __call__(self, *args):
        t0 = time.perf_counter()
        out = self.fn(*args)
        self.seconds += time.perf_counter() - t0
        self.calls += 1
        return out


def bench_arm(label: str, model_arm, rule_base: str, horizon: float, ts: float,
              substeps: int) -> dict:
    kw = dict(horizon=horizon, sample_time=ts, controller="exported", precision="double",
              rule_base=rule_base, theta0="random", noise=False)
    e = presets.sampled_experiment(model_arm, **kw)
    runner.run(presets.sampled_experiment(model_arm, **{**kw, "horizon": 0.01}))  # warm caches
    t0 = time.perf_counter()
    runner.run(e)
    project_s = time.perf_counter() - t0
    print(f"[{label}] (a) project runner.run: {project_s:.2f} s", flush=True)

    model = derive.derive_dynamics(e.model)
    plant = model if e.plant == e.model else derive.derive_dynamics(e.plant)
    theta0, _ = runner.initial_theta(e, model)
    config = e.config
    periods = round(horizon / ts)
    x0 = np.r_[np.asarray(config.reference.q0) + e.offset, config.reference.qd0]
    options = export.validate_options(export.ExportOptions(
        prefix=sampled_loop.EXPORTED_PREFIX, precision="double", sample_time=ts,
        rule_base=config.rule_base, seed=e.seed, theta0=e.theta0))
    files = export.export_package(e.model, f"{e.model.name}.toml", options)
    host = export.HostController(files, options.prefix)

    def loop(plant_fn):
        host.init()
        step = Clock(host.as_step_fn())
        fn = Clock(plant_fn)
        t0 = time.perf_counter()
        res = sampled_loop.run(fn, step, x0, periods, ts)
        return time.perf_counter() - t0, step.seconds, fn.seconds, res

    cvodes = sampled_loop.plant_integrator(plant, config, ts)
    wall_b, ctrl_b, plant_b, res_b = loop(cvodes)
    print(f"[{label}] (b) CVODES loop: {wall_b:.2f} s (controller step {ctrl_b:.2f} s, "
          f"plant {plant_b:.2f} s)", flush=True)
    wall_c, ctrl_c, plant_c, res_c = loop(numpy_plant(plant, config, ts, substeps))
    print(f"[{label}] (c) NumPy RK4 loop: {wall_c:.2f} s (controller step {ctrl_c:.2f} s, "
          f"plant {plant_c:.2f} s)", flush=True)
    rk4 = casadi_rk4_plant(plant, config, ts, substeps)
    wall_d, ctrl_d, plant_d, res_d = loop(rk4)
    print(f"[{label}] (d) CasADi RK4 plant loop: {wall_d:.2f} s (controller step "
          f"{ctrl_d:.2f} s, plant {plant_d:.2f} s)", flush=True)
    lib = c_loop(files, options.prefix, rk4, config.n)
    run_c_loop(lib, options.prefix, x0, 10, ts, config.n)
    wall_e, xs_e, taus_e = run_c_loop(lib, options.prefix, x0, periods, ts, config.n)
    # the same torques as (d) through the same plant: (e) is (d) without Python per period
    same_e = float(np.max(np.abs(taus_e - res_d.tau)))
    print(f"[{label}] (e) one C loop (exported step + generated RK4 plant): {wall_e:.3f} s; "
          f"max |tau difference| from (d) {same_e:.1e}", flush=True)
    dq_c = plant_gap(numpy_plant(plant, config, ts, substeps), res_b, ts)
    dq_d = plant_gap(rk4, res_b, ts)
    return {"arm": label, "n": config.n, "rule_base": rule_base, "periods": periods,
            "substeps": substeps,
            "project_s": project_s,
            "cvodes": {"wall_s": wall_b, "controller_s": ctrl_b, "plant_s": plant_b},
            "numpy": {"wall_s": wall_c, "controller_s": ctrl_c, "plant_s": plant_c,
                      "max_dq_vs_cvodes": dq_c},
            "casadi_rk4": {"wall_s": wall_d, "controller_s": ctrl_d, "plant_s": plant_d,
                           "max_dq_vs_cvodes": dq_d},
            "c_loop": {"wall_s": wall_e, "max_dtau_vs_casadi_rk4": same_e}}


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--horizon", type=float, default=20.0)
    parser.add_argument("--sample-time", type=float, default=1e-3)
    parser.add_argument("--substeps", type=int, default=None,
                        help="RK4 steps a period of the plants of (c)-(e) (default: 1 for the "
                             "paper arm, 4 for ur5_like, where one period agrees with CVODES "
                             "to its own tolerance)")
    args = parser.parse_args(argv)
    arms = (("paper (grid, N = 625)", derive.paper_arm(nominal=True), "grid", 1),
            ("ur5_like (per-joint, 6-DOF)", derive.shipped_arm("ur5_like"), "per-joint", 4))
    out = [bench_arm(label, arm, rb, args.horizon, args.sample_time, args.substeps or sub)
           for label, arm, rb, sub in arms]
    print()
    print(f"{args.horizon:g} s at {1 / args.sample_time:g} Hz, wall seconds (per period in us)")
    print()
    print("| arm | (a) runner.run | (b) CVODES loop | of which controller step | of which "
          "CVODES plant | (c) NumPy RK4 loop | (c) plant | (d) CasADi RK4 plant loop | "
          "(d) plant | (e) one C loop | RK4 substeps | (c)-(e) one period vs CVODES, max "
          "\\|x difference\\| |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in out:
        us = 1e6 / r["periods"]
        b, c, d = r["cvodes"], r["numpy"], r["casadi_rk4"]
        print(f"| {r['arm']} | {r['project_s']:.2f} | {b['wall_s']:.2f} | "
              f"{b['controller_s']:.2f} ({b['controller_s'] * us:.0f} us) | "
              f"{b['plant_s']:.2f} ({b['plant_s'] * us:.0f} us) | {c['wall_s']:.2f} | "
              f"{c['plant_s']:.2f} ({c['plant_s'] * us:.0f} us) | {d['wall_s']:.2f} | "
              f"{d['plant_s']:.2f} ({d['plant_s'] * us:.0f} us) | "
              f"{r['c_loop']['wall_s']:.3f} | {r['substeps']} | "
              f"{c['max_dq_vs_cvodes']:.1e}, {d['max_dq_vs_cvodes']:.1e} |")
    six = out[1]
    met = six["project_s"] < TARGET_6DOF_S
    print(f"\n6-DOF target (< {TARGET_6DOF_S:g} s for {args.horizon:g} s): project run "
          f"{six['project_s']:.2f} s -> {'met' if met else 'missed'}; fastest loop here "
          f"{min(six[k]['wall_s'] for k in ('cvodes', 'numpy', 'casadi_rk4', 'c_loop')):.3f} s "
          "(the one C loop (e))")
    result = {"horizon_s": args.horizon, "sample_time_s": args.sample_time,
              "arms": out, "target_6dof_met": met}
    print(json.dumps(result))
    return result


if __name__ == "__main__":
    main()
