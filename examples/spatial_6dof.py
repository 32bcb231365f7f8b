"""The RMFC on a 6-DOF spatial arm (UR5-like DH geometry, derive/arms/ur5_like.toml).

Per-joint rule base (joint i's rules read (q_i, qd_i): K^2 rules each, where the full grid
would need K^12), the reference model, labels and open parameters chosen for the arm by
`rmfc_codegen.design`, gravity along -z, and a disturbance of the paper's kind (eq. 32:
sin(qd) coupling between the joints plus a sin(t) term) scaled to the arm's torques. The
plant starts 0.2 rad away from the reference on every joint.

    python examples/spatial_6dof.py [--horizon 10] [--labels 5] [--noise] [--out DIR]

Writes results.npz, summary.json, run.json, fig5_reference.png, fig6/7 (tracking error) and
joints.png (q and q_M of each joint) into DIR (default examples/out/spatial_6dof).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from derive.arm import ARMS_DIR
from rmfc_codegen import design
from rmfc_codegen.experiments import metrics, presets, runner, writer
from rmfc_codegen.experiments import setup as arm_setup

ARM = ARMS_DIR / "ur5_like.toml"
OFFSET = 0.2  # rad: initial error of every joint
# vartheta0 = factor * max |z_i| / phi: spec Section 4's 1.35 tracks without noise; with the
# paper's noise box the lightest wrist joint needs a stronger robust term (4 tracks it).
VARTHETA_FACTOR = {False: design.VARTHETA_FACTOR, True: 4.0}


def run(horizon: float = 10.0, labels: int = 5, noise: bool = False,
        backend: str | None = None, progress: bool = False) -> tuple[arm_setup.ArmSetup, object]:
    """Set up, compile and simulate; returns (setup, runner.Result)."""
    setup = arm_setup.setup_arm(ARM, rule_base="per-joint", labels=labels, noise=noise,
                                vartheta_factor=VARTHETA_FACTOR[noise])
    experiment = presets.arm_experiment(setup, horizon=horizon, backend=backend, offset=OFFSET)
    result = runner.run(experiment, progress=progress)
    return setup, result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--horizon", type=float, default=10.0)
    parser.add_argument("--labels", type=int, default=5)
    parser.add_argument("--noise", action="store_true")
    parser.add_argument("--out", default=str(Path(__file__).parent / "out" / "spatial_6dof"))
    args = parser.parse_args()
    start = time.perf_counter()
    setup, result = run(args.horizon, args.labels, args.noise, progress=True)
    written = writer.write_results(Path(args.out), [result], {
        "arm": setup.name, "horizon": args.horizon, "step": setup.step, "offset": OFFSET,
        "labels": args.labels, "config": repr(setup.config)}, joints_title=setup.name)
    figures = [f for f in written if f.suffix == ".png"]
    first, last = metrics.convergence(result.trajectory)
    print(f"{setup.name}: n = {setup.config.n}, per-joint, N = {args.labels ** 2} rules per "
          f"joint, step {setup.step:g} s, {args.horizon:g} s simulated in "
          f"{time.perf_counter() - start:.1f} s")
    print(writer.format_joint_table(result.summary, first, last))
    print("figures:", ", ".join(str(f) for f in figures))


if __name__ == "__main__":
    main()
