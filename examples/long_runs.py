"""Long noisy runs of the digital RMFC (issue 11): what holds the adaptive parameters.

The paper arm (model paper_2link_nominal, plant paper_2link, grid rule base), the CasADi
controller with the implicit step at 1 kHz, the paper's measurement noise, seed 0, with the
adaptation's open parameters changed as one VARIANT says. Prints RMS of q - q_M and max |tau|
per window, vartheta and ghat at the window ends, and the last window against 10-20 s: the
figures of docs/discrete-rmfc.md, "Long runs".

    python examples/long_runs.py --variant paper --horizon 300          # the paper's law
    python examples/long_runs.py --variant leak+floor --horizon 1000 --theta0 random

The two variants that are options of `rmfc sampled` ("floor": --omega-min 0.03 0.125,
"leak": --vartheta-leak 0.3) give the same run from the command line; the others change
fields that only a configuration can (d0, vartheta_max, a smaller leak).
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace

import numpy as np

import derive
from rmfc_codegen.experiments import presets, runner

FLOOR = {"omega_min": (0.03, 0.125)}  # omega_max / 2 of the paper's box
D0 = (0.84, 0.245)  # the paper configuration's dead zone (config.Adaptation.d0)
VARIANTS = {
    "paper": {},
    "floor": FLOOR,
    "d0x1.2": {"d0": tuple(1.2 * v for v in D0)},
    "d0x1.5+floor": {"d0": tuple(1.5 * v for v in D0), **FLOOR},
    "bound+floor": {"vartheta_max": (12.0, 30.0), **FLOOR},
    "leak0.05+floor": {"vartheta_leak": 0.05, **FLOOR},
    "leak": {"vartheta_leak": 0.3},
    "leak+floor": {"vartheta_leak": 0.3, **FLOOR},
}


def windows(horizon: float, width: float) -> list[tuple[float, float]]:
    """10-20 s, then consecutive windows of `width` s (the last one the last `width` s)."""
    return [(10.0, 20.0)] + [(a, min(a + width, horizon))
                             for a in np.arange(0.0, horizon - 1e-9, width)]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--variant", choices=sorted(VARIANTS), default="leak+floor")
    parser.add_argument("--horizon", type=float, default=300.0, help="s (default 300)")
    parser.add_argument("--theta0", choices=("nominal", "random"), default="nominal")
    parser.add_argument("--sliding-time", type=float, default=None,
                        help="s (default: the noisy sensors' 3 ms; 0: deadbeat, the step "
                             "the doc's single-mechanism runs used)")
    parser.add_argument("--window", type=float, default=100.0,
                        help="s, the reporting window (default 100, as the doc's tables)")
    args = parser.parse_args(argv)
    if not 20.0 < args.horizon <= 1e4:
        parser.error(f"--horizon: {args.horizon} s must be in (20, 1e4] s")
    if not 1.0 <= args.window <= args.horizon:
        parser.error(f"--window: {args.window} s must be in [1, --horizon] s")
    e = presets.sampled_experiment(derive.paper_arm(nominal=True), controller="casadi",
                                   rule_base="grid", theta0=args.theta0, noise=True,
                                   horizon=args.horizon, discretisation="implicit", seed=0,
                                   sliding_time=args.sliding_time)
    ad = replace(e.config.adaptation, **VARIANTS[args.variant])
    e = replace(e, config=replace(e.config, adaptation=ad))
    start = time.perf_counter()
    traj = runner.run(e).trajectory
    t, err, tau = np.asarray(traj.t), np.asarray(traj.q) - np.asarray(traj.qM), traj.tau
    print(f"{args.variant}, theta0 {args.theta0}, {args.horizon:g} s in "
          f"{time.perf_counter() - start:.0f} s; joint 1 / joint 2")
    print("| window (s) | RMS q - qM (rad) | max abs(tau) (N m) | vartheta at end | ghat at end |")
    print("|---|---|---|---|---|")
    rows = []
    for a, b in windows(args.horizon, args.window):
        m, mt = (t >= a) & (t < b), (t[:-1] >= a) & (t[:-1] < b)
        end = min(np.searchsorted(t, b), len(t) - 2)
        rms, peak = np.sqrt((err[m] ** 2).mean(axis=0)), np.abs(tau[mt]).max(axis=0)
        rows.append((rms, peak))
        print(f"| {a:g}-{b:g} | {rms[0]:.4f} / {rms[1]:.4f} | {peak[0]:.0f} / {peak[1]:.0f} "
              f"| {traj.vartheta[end][0]:.3f} / {traj.vartheta[end][1]:.3f} "
              f"| {traj.ghat[end][0]:.4f} / {traj.ghat[end][1]:.4f} |")
    (rms0, peak0), (rms1, peak1) = rows[0], rows[-1]
    print(f"last window / 10-20 s: RMS {rms1[0] / rms0[0]:.2f} / {rms1[1] / rms0[1]:.2f}, "
          f"max |tau| {peak1[0] / peak0[0]:.2f} / {peak1[1] / peak0[1]:.2f} (issue 11: <= 1.2)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
