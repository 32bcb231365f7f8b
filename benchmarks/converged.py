"""The paper's scenarios with the old default (classical RK4 at 1/64 ms, records only), the
new converged default (RK4 at presets.CONVERGED_STEP = 1/256 ms, with tau's statistics over
every step, as `rmfc paper` runs it) and ROS2 (rmfc_codegen.stiff, linearly implicit in the
tanh layer, its compiled loop gated by the dead zone) at 1/64, 1/128 and 1/256 ms, side by
side in one process on the C driver: wall time of each run (compilation outside the clock)
and its figures (RMS of q - q_M per window, max |tau| and tau's total variation per second,
both over every step). The old default's figures come from a second, untimed run with
tau's statistics (the same trajectory bit for bit).

    python benchmarks/converged.py [--horizon 20] [--scenarios random-clean,nominal-clean]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

import derive
from rmfc_codegen import build, initialise, simulate
from rmfc_codegen.config import paper_config
from rmfc_codegen.experiments import presets
from rmfc_codegen.experiments.metrics import max_abs_tau, window_stats

# (method, steps per ms, timed with tau's statistics)
RUNS = (("rk4", 64, False), ("rk4", 256, True), ("ros2", 64, True), ("ros2", 128, True),
        ("ros2", 256, True))


def figures(tr: simulate.Trajectory, horizon: float) -> dict:
    """RMS per window, max |tau| and tau's total variation / s over every step."""
    rms, _ = window_stats(tr.t, tr.q - tr.qM)
    return {"rms": rms, "max_tau": max_abs_tau(tr), "tv": tr.tau_tv / horizon}


def run(scenario: str, method: str, per_ms: int, stats: bool, horizon: float) -> tuple:
    """(wall time in s, figures) of one run."""
    config = presets.scenario_config(paper_config(), scenario, presets.DEFAULT_SEED)
    model = derive.derive_dynamics(derive.paper_arm(nominal=True))
    plant = derive.derive_dynamics(derive.paper_arm())
    seed = presets.DEFAULT_SEED
    theta0 = (initialise.random_theta0(config, seed) if scenario.startswith("random") else
              np.asarray(initialise.nominal_theta0(config, model, seed=seed)[0], dtype=float))
    cl = build.build_closed_loop(config, plant)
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
    args = ap.parse_args()
    print("| scenario | method | step (ms) | tau stats | wall (s) | RMS per window (joint 1 / 2) "
          "| max abs(tau) (N m) | TV of tau (N m/s) |")
    print("|---|---|---|---|---|---|---|---|")
    for scenario in args.scenarios.split(","):
        for method, per_ms, stats in RUNS:
            wall, f = run(scenario, method, per_ms, stats, args.horizon)
            rms = "; ".join(f"{k}: {v[0]:.4g} / {v[1]:.4g}" for k, v in f["rms"].items() if v)
            print(f"| {scenario} | {method} | 1/{per_ms} | {'yes' if stats else 'no'} | "
                  f"{wall:.1f} | {rms} | {f['max_tau'][0]:.1f} / {f['max_tau'][1]:.1f} | "
                  f"{f['tv'][0]:.4g} / {f['tv'][1]:.4g} |", flush=True)


if __name__ == "__main__":
    main()
