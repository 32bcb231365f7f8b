"""The paper's scenarios with the old default (classical RK4 at 1/64 ms, records only), RK4's
converged step (1/256 ms, with tau's statistics over every step, `rmfc paper`'s default
before ETD2) and ROS2 (rmfc_codegen.stiff, linearly implicit in the
tanh layer, its compiled loop gated by the dead zone) at 1/64, 1/128 and 1/256 ms, side by
side in one process on the C driver: wall time of each run (compilation outside the clock)
and its figures (RMS of q - q_M per window, max |tau| and tau's total variation per second,
both over every step). The old default's figures come from a second, untimed run with
tau's statistics (the same trajectory bit for bit).

ETD2 (rmfc_codegen.stiff.etd2_step, exponential in the tanh layer: docs/exponential-layer.md)
at 1/64, 1/96 and 1/128 ms; its compiled loop evaluates its stages split as the RK4 driver
does (rmfc_codegen.driver). The issue-time baseline (issue 17), `rk4-unsplit:64`: RK4 at
1/64 ms, records only, with the driver as it was then (the closed loop without its split,
`dataclasses.replace(cl, rule_blocks=())`: every stage by the generated rhs, the VM's bits).
After each scenario one line gives ETD2 1/64 ms's wall time over each RK4 1/64 ms baseline
(and its figures' largest change against RK4 1/256 ms), for the runs present.

    python benchmarks/converged.py [--horizon 20] [--scenarios random-clean,nominal-clean]
        [--runs rk4-unsplit:64,rk4:64,etd2:64,rk4:256]
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import numpy as np

import derive
from rmfc_codegen import build, initialise, simulate
from rmfc_codegen.config import paper_config
from rmfc_codegen.experiments import presets
from rmfc_codegen.experiments.metrics import max_abs_tau, window_stats

# (name, steps per ms, timed with tau's statistics); name "rk4-unsplit" is RK4 on the
# driver without the closed loop's split (UNSPLIT)
RUNS = (("rk4-unsplit", 64, False), ("rk4", 64, False), ("rk4", 256, True),
        ("ros2", 64, True), ("ros2", 128, True), ("ros2", 256, True), ("etd2", 64, True),
        ("etd2", 96, True), ("etd2", 128, True))
UNSPLIT = "rk4-unsplit"
LABELS = {(UNSPLIT, 64): "RK4 1/64, unsplit driver (issue-time)",
          ("rk4", 64): "RK4 1/64, split driver"}


def figures(tr: simulate.Trajectory, horizon: float) -> dict:
    """RMS per window, max |tau| and tau's total variation / s over every step."""
    rms, _ = window_stats(tr.t, tr.q - tr.qM)
    return {"rms": rms, "max_tau": max_abs_tau(tr), "tv": tr.tau_tv / horizon}


def run(scenario: str, name: str, per_ms: int, stats: bool, horizon: float) -> tuple:
    """(wall time in s, figures) of one run (`name` as in RUNS)."""
    method = "rk4" if name == UNSPLIT else name
    config = presets.scenario_config(paper_config(), scenario, presets.DEFAULT_SEED)
    model = derive.derive_dynamics(derive.paper_arm(nominal=True))
    plant = derive.derive_dynamics(derive.paper_arm())
    seed = presets.DEFAULT_SEED
    theta0 = (initialise.random_theta0(config, seed) if scenario.startswith("random") else
              np.asarray(initialise.nominal_theta0(config, model, seed=seed)[0], dtype=float))
    cl = build.build_closed_loop(config, plant)
    if name == UNSPLIT:  # the driver as at issue 17's filing: no split, the VM's bits
        cl = dataclasses.replace(cl, rule_blocks=())
    x0 = build.initial_state(cl, theta0)
    noise = simulate.make_noise_samples(config, horizon) if config.noise.enabled else None
    h = 1e-3 / per_ms
    common = {"noise_samples": noise, "theta0": theta0, "backend": "driver",
              "output_every": per_ms, "progress": False, "method": method, "plant": plant}
    simulate.simulate(cl, x0, 2e-3, h, **common, tau_stats=stats)  # compile outside the clock
    start = time.perf_counter()
    tr = simulate.simulate(cl, x0, horizon, h, **common, tau_stats=stats)
    wall = time.perf_counter() - start
    if tr.tau_tv is None:
        tr = simulate.simulate(cl, x0, horizon, h, **common, tau_stats=True)
    return wall, figures(tr, horizon)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--horizon", type=float, default=presets.DEFAULT_HORIZON)
    ap.add_argument("--scenarios", default=",".join(presets.SCENARIOS))
    ap.add_argument("--runs", default=None,
                    help="name:steps-per-ms,... (a subset of RUNS; default all)")
    args = ap.parse_args()
    runs = RUNS
    if args.runs:
        wanted = [tuple(r.split(":")) for r in args.runs.split(",")]
        runs = tuple(r for r in RUNS if (r[0], str(r[1])) in wanted)
        if len(runs) != len(wanted):
            ap.error(f"--runs must name entries of {[f'{m}:{k}' for m, k, _ in RUNS]}")
    summary = []
    print("| scenario | method | step (ms) | tau stats | wall (s) | RMS per window (joint 1 / 2) "
          "| max abs(tau) (N m) | TV of tau (N m/s) |")
    print("|---|---|---|---|---|---|---|---|")
    for scenario in args.scenarios.split(","):
        done = {}
        for name, per_ms, stats in runs:
            wall, f = run(scenario, name, per_ms, stats, args.horizon)
            done[(name, per_ms)] = wall, f
            rms = "; ".join(f"{k}: {v[0]:.4g} / {v[1]:.4g}" for k, v in f["rms"].items() if v)
            print(f"| {scenario} | {LABELS.get((name, per_ms), name)} | 1/{per_ms} | "
                  f"{'yes' if stats else 'no'} | {wall:.2f} | {rms} | "
                  f"{f['max_tau'][0]:.1f} / {f['max_tau'][1]:.1f} | "
                  f"{f['tv'][0]:.4g} / {f['tv'][1]:.4g} |", flush=True)
        summary.append(ratio_line(scenario, done))
    print()
    for line in summary:
        print(line)


def _values(f: dict) -> np.ndarray:
    """A run's figures as one vector (RMS per window, max |tau|, TV of tau)."""
    rms = [v for k in sorted(f["rms"]) if f["rms"][k] for v in f["rms"][k]]
    return np.concatenate([rms, f["max_tau"], f["tv"]])


def ratio_line(scenario: str, done: dict) -> str:
    """ETD2 1/64 ms's wall time over RK4 1/64 ms (split driver) and over the issue-time
    baseline (unsplit driver), and its figures' largest relative change against RK4
    1/256 ms, for the runs present."""
    if ("etd2", 64) not in done:
        return f"{scenario}: no etd2:64 run"
    wall, f = done[("etd2", 64)]
    parts = [f"{LABELS[k]}: {wall / done[k][0]:.2f}x" for k in (("rk4", 64), (UNSPLIT, 64))
             if k in done]
    if ("rk4", 256) in done:
        ref = _values(done[("rk4", 256)][1])
        parts.append(f"figures vs RK4 1/256: {np.max(np.abs(_values(f) - ref) / np.abs(ref)):.2%}")
    return f"{scenario}: ETD2 1/64 wall over " + "; ".join(parts)


if __name__ == "__main__":
    main()
