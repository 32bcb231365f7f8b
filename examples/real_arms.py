"""The RMFC on real robot descriptions (issue 12, item 4): UR5 and the Panda arm from the
URDFs of the example-robot-data package, against a plant the design model does not know.

For each arm: the serial chain to the tool flange (UR5: ``tool0``; Panda: ``panda_link8``,
the fingers locked and the hand merged into link 7), the per-joint rule base, the CasADi
controller with the implicit robust term (`rmfc_codegen.discrete`), sampled every
SAMPLE_TIME s, theta0 fitted to the model without payload (paper Remark 4), and the plant:
the same chain with PAYLOAD_KG at the flange (`derive.arm.with_point_mass` at the tip link's
origin), integrated by Pinocchio's forward dynamics (``plant_engine = "pinocchio"``) or by
derive's model (``--plant-engine derive``), torque clamped to the URDF's effort limits.
A joint whose range keeps 0 too close to a limit for the default reference (Panda joints 4
and 6) is measured from the middle of its range, and Panda's joint 2 from -1.1 rad, so that
the reference never takes joints 1 and 3 through the configuration where their axes align
(`experiments.presets.centred_arms`: `design.defaults.design_centres`,
`derive.arm.shift_joint_zeros`); the table's q is the URDF's.

The run is `experiments.presets.sampled_experiment` through `experiments.runner.run`, as
`rmfc sampled` does. Per joint the table prints the 10-20 s RMS of q - q_M, max |tau|
against the effort limit, the fraction of periods at the limit, the closest approach to the
position limits, and per arm whether every value stayed finite and theta in its box; the
targets (TARGET_RMS, MAX_SATURATION) are checked and the exit code is 1 if one is missed.

    python examples/real_arms.py                     # both arms, 20 s
    python examples/real_arms.py --arm ur5 --horizon 2 --plant-engine derive
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from derive.arm import Arm, with_point_mass
from derive.pinocchio_model import robots_dir
from derive.urdf import read_urdf
from rmfc_codegen.errors import ExperimentError
from rmfc_codegen.experiments import presets, runner
from rmfc_codegen.experiments.runner import Result

PAYLOAD_KG = 1.0  # at the flange, unknown to the design model (issue 12, item 4)
SAMPLE_TIME = 1e-3  # s: 1 kHz
HORIZON = 20.0  # s
TARGET_RMS = 0.02  # rad, every joint over 10-20 s
MAX_SATURATION = 0.05  # fraction of periods any joint may spend at its effort limit


@dataclass(frozen=True)
class RealArm:
    """A URDF of example-robot-data (path under its ``robots`` folder) and its selection."""

    urdf: str
    tip: str
    lock: tuple[tuple[str, float | None], ...] = ()


ARMS = {
    "ur5": RealArm("ur_description/urdf/ur5_robot.urdf", tip="tool0"),
    "panda": RealArm("panda_description/urdf/panda.urdf", tip="panda_link8",
                     lock=(("panda_finger_joint1", None), ("panda_finger_joint2", None))),
}


@dataclass(frozen=True)
class ArmCase:
    """The design model, the plant (with the payload) and the joint zeros of one arm."""

    name: str
    model: Arm
    plant: Arm
    zeros: tuple[float, ...]


def arm_case(name: str, payload: float = PAYLOAD_KG) -> ArmCase:
    """The design model and the plant of one of ARMS (module docstring)."""
    folder = robots_dir()
    if folder is None:
        raise SystemExit("real_arms: example-robot-data is not installed "
                         "(pip install 'rmfc-codegen[plant]')")
    spec = ARMS[name]
    imp = read_urdf(Path(folder) / spec.urdf, tip=spec.tip, lock=dict(spec.lock))
    # the flange: the tip link's origin in the last link's frame (moving a joint's zero
    # moves no link frame, only where q = 0 is)
    flange = np.asarray(imp.chain.tip_pose)[:3, 3]
    model, plant, zeros = presets.centred_arms(
        imp.arm, with_point_mass(imp.arm, payload, flange))
    return ArmCase(name, model, plant, zeros)


def run_arm(case: ArmCase, horizon: float = HORIZON, plant_engine: str = "pinocchio"
            ) -> Result:
    """One closed-loop run of `case` (module docstring) through the experiment runner."""
    experiment = presets.sampled_experiment(
        case.model, horizon=horizon, sample_time=SAMPLE_TIME, controller="casadi",
        rule_base="per-joint", theta0="nominal", plant=case.plant,
        plant_engine=plant_engine, discretisation="implicit")
    return runner.run(experiment)


def rms_window(result: Result) -> list[float]:
    """Per joint, the RMS of q - q_M over the last window the run reaches (10-20 s for a
    20 s run)."""
    for window in ("10-20", "2-10", "0-2"):
        values = result.summary["rms"][window]
        if values is not None:
            return values
    raise AssertionError("a run reaches at least the first window")  # pragma: no cover


def table(case: ArmCase, result: Result) -> tuple[str, bool]:
    """The per-joint table of one run and whether every target is met."""
    s = result.summary
    use = s["limit_use"]
    rms = rms_window(result)
    effort = [link.effort for link in case.plant.links]
    q = np.asarray(result.trajectory.q) + np.asarray(case.zeros)
    lines = [f"{case.name}: {case.model.n} joints, payload {PAYLOAD_KG:g} kg at the flange, "
             f"{result.experiment.loop.plant_engine} plant, {result.experiment.horizon:g} s",
             f"{'joint':<22}{'RMS (rad)':>11}{'max|tau|':>10}{'effort':>8}{'sat.':>7}"
             f"{'q min':>8}{'q max':>8}{'margin':>8}  ok"]
    ok_all = bool(s["finite"]) and bool(s["theta_in_box"])
    for i, link in enumerate(case.plant.links):
        sat = s["saturation_fraction"][i]
        margin = use["range_margin"][i]
        ok = rms[i] < TARGET_RMS and sat <= MAX_SATURATION and (margin is None or margin >= 0)
        ok_all &= ok
        lines.append(f"{link.joint_name or i + 1!s:<22}{rms[i]:>11.5f}{s['max_tau'][i]:>10.2f}"
                     f"{effort[i] if effort[i] is not None else float('nan'):>8.1f}"
                     f"{sat:>7.4f}{q[:, i].min():>8.3f}{q[:, i].max():>8.3f}"
                     f"{margin if margin is not None else float('nan'):>8.3f}  "
                     f"{'yes' if ok else 'NO'}")
    lines.append(f"finite: {s['finite']}, theta in box: {s['theta_in_box']}, "
                 f"failed steps: {s['failed_steps']}, {result.seconds:.1f} s wall")
    return "\n".join(lines), ok_all


def main(argv: list[str] | None = None) -> int:
    """Run the arms, print their tables; exit 1 if a target is missed."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--arm", choices=sorted(ARMS), action="append",
                        help="arm to run (repeatable; default: all)")
    parser.add_argument("--horizon", type=float, default=HORIZON, help="s (default 20)")
    parser.add_argument("--plant-engine", choices=("pinocchio", "derive"), default="pinocchio",
                        help="what integrates the plant (default pinocchio)")
    args = parser.parse_args(argv)
    ok = True
    for name in args.arm or list(ARMS):
        case = arm_case(name)
        try:
            result = run_arm(case, args.horizon, args.plant_engine)
        except ExperimentError as exc:  # e.g. a runner that refuses Pinocchio with CasADi
            print(f"real_arms: {exc}", file=sys.stderr)
            return 2
        text, good = table(case, result)
        print(text + "\n", flush=True)
        ok &= good
    print("every target met" if ok else "a target was missed")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
