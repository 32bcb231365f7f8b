"""The planar 3-link arm (derive/arms/planar_3link.toml) with the paper's full rule grid and
with the per-joint rule base, side by side.

Full grid: every joint's rules read all six inputs, N = K^6 rules per joint (729 for K = 3,
15 625 for K = 5); per joint: joint i's rules read (q_i, qd_i), N = K^2. Same arm, reference
model, labels, open-parameter recipe (`rmfc_codegen.design`), disturbance of eq. 32's kind and
theta0 (least squares on the arm's model); the plant starts 0.3 rad off the reference.

    python examples/planar_3link.py [--horizon 10] [--labels 3] [--out DIR]

K = 5 works too but the grid then has 93 768 states and runs ~30x slower than real time on
one core. Writes `comparison.png` and, per rule base, the outputs of `rmfc simulate` into
DIR/grid and DIR/per-joint (default DIR: examples/out/planar_3link).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from derive.arm import ARMS_DIR
from rmfc_codegen import design
from rmfc_codegen.experiments import metrics, presets, runner, writer
from rmfc_codegen.experiments import setup as arm_setup

ARM = ARMS_DIR / "planar_3link.toml"
OFFSET = 0.3  # rad: initial error of every joint
RULE_BASES = ("grid", "per-joint")


def run(rule_base: str, horizon: float, labels: int, progress: bool = False
        ) -> tuple[arm_setup.ArmSetup, object, float]:
    """(setup, runner.Result, wall seconds) of one rule base."""
    start = time.perf_counter()
    setup = arm_setup.setup_arm(ARM, rule_base=rule_base, labels=labels)
    result = runner.run(presets.arm_experiment(setup, horizon=horizon, offset=OFFSET),
                        progress=progress)
    return setup, result, time.perf_counter() - start


def comparison_figure(path: Path, runs: dict[str, tuple]) -> Path:
    """Tracking error (top) and torque (bottom) of each rule base, one column each."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, len(runs), figsize=(6 * len(runs), 6.5), sharex=True,
                             sharey="row", squeeze=False)
    for col, (name, (setup, result, _)) in enumerate(runs.items()):
        tr = result.trajectory
        err = tr.q - tr.qM
        for j in range(err.shape[1]):
            axes[0, col].plot(tr.t, err[:, j], lw=0.9, label=f"joint {j + 1}")
            axes[1, col].plot(tr.t, tr.tau[:, j], lw=0.5, label=f"joint {j + 1}")
        n_rules = design.rules_per_joint(name, setup.config.n, setup.config.labels[0].count)
        axes[0, col].set_title(f"{name}: N = {n_rules:,} rules per joint")
        axes[0, col].set_ylabel("$q - q_M$ (rad)")
        axes[1, col].set_ylabel(r"$\tau$ (N m)")
        axes[1, col].set_xlabel("t (s)")
        for ax in axes[:, col]:
            ax.grid(alpha=0.3)
        axes[0, col].legend(loc="upper right", fontsize=8)
    fig.suptitle("planar 3-link arm: full grid vs per-joint rule base")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--horizon", type=float, default=10.0)
    parser.add_argument("--labels", type=int, default=3)
    parser.add_argument("--out", default=str(Path(__file__).parent / "out" / "planar_3link"))
    args = parser.parse_args()
    out = Path(args.out)
    runs = {}
    for name in RULE_BASES:
        runs[name] = run(name, args.horizon, args.labels, progress=True)
        setup, result, seconds = runs[name]
        writer.write_results(out / name, [result], {
            "arm": setup.name, "rule_base": name, "horizon": args.horizon,
            "step": setup.step, "offset": OFFSET, "config": repr(setup.config)},
            joints_title=setup.name)
    print(f"{'rule base':<10} {'N':>7} {'states':>7} {'step':>8} {'wall s':>7}  "
          "RMS q - qM over the last half (per joint)")
    for name, (setup, result, seconds) in runs.items():
        _, last = metrics.convergence(result.trajectory)
        n_rules = design.rules_per_joint(name, setup.config.n, args.labels)
        states = 4 * 3 + 3 * (2 * n_rules + 1) + 3
        print(f"{name:<10} {n_rules:>7,} {states:>7,} {setup.step:>8g} {seconds:>7.1f}  "
              + "  ".join(f"{v:.4f}" for v in last)
              + ("" if result.summary["theta_in_box"] else "  (box violated)"))
    print("figure:", comparison_figure(out / "comparison.png", runs))
    assert all(np.isfinite(r[1].trajectory.q).all() for r in runs.values())


if __name__ == "__main__":
    main()
