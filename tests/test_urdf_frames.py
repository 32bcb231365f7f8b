"""URDF chains in their own frames (`kind = "frames"`) against Pinocchio: the example-robot-
data UR5, that UR5 with its elbow origin rolled by 1e-7 .. 1e-4 rad and calibrated by random
offsets in every joint origin, and a two-joint chain whose second axis is tilted by 2e-9 ..
1e-5 rad from the first: the cases where a DH conversion is ill-conditioned."""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest

import derive
from derive.pinocchio_model import PinocchioArm, random_states, relative_errors, robots_dir
from derive.urdf import arm_to_urdf, load_any, read_urdf
from tests.conftest import require

require("pinocchio")
ROBOTS = robots_dir()
pytestmark = pytest.mark.skipif(ROBOTS is None, reason="example-robot-data is not installed")
RTOL = 1e-9  # the bound on every relative error against Pinocchio
SAMPLES = 5


def assert_matches_pinocchio(path: Path, seed: int = 0, **selection: object) -> dict:
    """derive (frames) against Pinocchio on the same file at random states within limits."""
    imp = read_urdf(path, **selection)
    assert imp.arm.kind == "frames"
    dyn = derive.derive_dynamics(imp.arm)
    reference = PinocchioArm.from_urdf(path, [j.name for j in imp.chain.joints],
                                       imp.arm.gravity, dict(imp.chain.locked))
    worst = relative_errors(dyn, reference,
                            random_states(imp.arm, np.random.default_rng(seed), SAMPLES))
    assert max(worst.values()) < RTOL, worst
    return worst


def _ur5() -> Path:
    return ROBOTS / "ur_description" / "urdf" / "ur5_robot.urdf"


def _edited(tmp_path: Path, name: str, edit: dict[str, tuple[np.ndarray, np.ndarray]]) -> Path:
    """The UR5 URDF with (xyz, rpy) offsets added to the origins of the named joints."""
    tree = ET.parse(_ur5())
    for joint in tree.getroot().findall("joint"):
        if joint.get("name") in edit:
            origin = joint.find("origin")
            dxyz, drpy = edit[joint.get("name")]
            for key, delta in (("xyz", dxyz), ("rpy", drpy)):
                values = np.array([float(v) for v in origin.get(key).split()]) + delta
                origin.set(key, " ".join(repr(float(v)) for v in values))
    path = tmp_path / name
    tree.write(path)
    return path


def test_ur5_matches_pinocchio() -> None:
    assert_matches_pinocchio(_ur5())


@pytest.mark.parametrize("roll", [1e-7, 1e-6, 1e-5, 1e-4])
def test_ur5_with_rolled_elbow_matches_pinocchio(tmp_path: Path, roll: float) -> None:
    path = _edited(tmp_path, "ur5_rolled.urdf",
                   {"elbow_joint": (np.zeros(3), np.array([roll, 0.0, 0.0]))})
    assert_matches_pinocchio(path)


def test_calibrated_ur5_matches_pinocchio(tmp_path: Path) -> None:
    # Offsets of 1e-6 .. 1e-3 (m and rad, log-uniform, random sign) in every joint origin.
    rng = np.random.default_rng(12)
    names = ["shoulder_pan_joint", "shoulder_lift_joint", "elbow_joint", "wrist_1_joint",
             "wrist_2_joint", "wrist_3_joint"]

    def offsets() -> np.ndarray:
        return rng.choice([-1.0, 1.0], 3) * 10.0 ** rng.uniform(-6, -3, 3)

    path = _edited(tmp_path, "ur5_calibrated.urdf",
                   {name: (offsets(), offsets()) for name in names})
    assert_matches_pinocchio(path, seed=3)


TWO_JOINT = """<?xml version="1.0"?>
<robot name="tilted">
  <link name="base"/>
  <link name="a"><inertial><origin xyz="0.1 0.02 0.25" rpy="0.1 0.2 0.3"/><mass value="2.0"/>
    <inertia ixx="0.03" ixy="0.001" ixz="0.002" iyy="0.04" iyz="0.003" izz="0.02"/></inertial>
  </link>
  <link name="b"><inertial><origin xyz="0.3 0.01 -0.02" rpy="-0.2 0.1 0.4"/><mass value="1.5"/>
    <inertia ixx="0.01" ixy="0.0005" ixz="0.0" iyy="0.02" iyz="0.001" izz="0.015"/></inertial>
  </link>
  <joint name="j1" type="revolute"><parent link="base"/><child link="a"/>
    <origin xyz="0 0 0.1" rpy="0 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-3" upper="3" effort="50" velocity="3"/></joint>
  <joint name="j2" type="revolute"><parent link="a"/><child link="b"/>
    <origin xyz="0.4 0.05 0.3" rpy="0 0 0"/><axis xyz="{axis}"/>
    <limit lower="-3" upper="3" effort="50" velocity="3"/></joint>
</robot>
"""


@pytest.mark.parametrize("tilt", [2e-9, 1e-8, 3e-8, 1e-7, 1e-6, 1e-5])
def test_nearly_parallel_axes_match_pinocchio(tmp_path: Path, tilt: float) -> None:
    # The second axis tilted by `tilt` rad from the first (z), about x; gravity along -x so
    # that both joints carry a gravity torque.
    path = tmp_path / "tilted.urdf"
    path.write_text(TWO_JOINT.format(axis=f"0 {math.sin(tilt)!r} {math.cos(tilt)!r}"))
    assert_matches_pinocchio(path, gravity=(-9.81, 0.0, 0.0))


def test_frames_arm_round_trips_through_toml(tmp_path: Path) -> None:
    # The frames kind is a TOML format too: writing the mapping and loading it back gives the
    # same arm (and so the same dynamics).
    arm = read_urdf(_ur5()).arm
    text = "\n".join(_toml_lines(derive.arm_to_mapping(arm)))
    (tmp_path / "ur5.toml").write_text(text)
    assert derive.load_arm(tmp_path / "ur5.toml") == arm


def _toml_lines(data: dict) -> list[str]:
    def value(v: object) -> str:
        if isinstance(v, str):
            return f'"{v}"'
        if isinstance(v, list):
            return "[" + ", ".join(value(x) for x in v) + "]"
        return repr(v)

    lines = [f"{k} = {value(v)}" for k, v in data.items() if k != "links"]
    for link in data["links"]:
        lines += ["", "[[links]]"] + [f"{k} = {value(v)}" for k, v in link.items()]
    return lines


# --- the [chain] selection of an arm written by hand (issue 12, item 1) ---------------------

UR5_LIKE = derive.arm_path("ur5_like")


def _with_chain(tmp_path: Path, chain: str) -> Path:
    path = tmp_path / "ur5_like_chain.toml"
    path.write_text(UR5_LIKE.read_text() + "\n[chain]\n" + chain + "\n")
    return path


def test_toml_lock_matches_pinocchio_reduced_model(tmp_path: Path) -> None:
    """A hand-written DH arm with its wrist_2 joint locked at 0.3 rad ([chain] lock) against
    Pinocchio's buildReducedModel of the full arm's URDF locked at the same value."""
    arm = derive.load_arm(UR5_LIKE)
    sub = load_any(_with_chain(tmp_path, "lock = { wrist_2 = 0.3 }"))
    assert sub.kind == "frames" and sub.n == 5
    assert [link.joint_name for link in sub.links] == [
        "shoulder_pan", "shoulder_lift", "elbow", "wrist_1", "wrist_3"]
    # the locked link's mass went into the link before it
    assert sub.links[3].mass == pytest.approx(arm.links[3].mass + arm.links[4].mass)
    full = tmp_path / "full.urdf"
    full.write_text(arm_to_urdf(arm))
    reference = PinocchioArm.from_urdf(full, [link.joint_name for link in sub.links],
                                       (0.0, 0.0, -9.81), {"wrist_2": 0.3})
    worst = relative_errors(derive.derive_dynamics(sub), reference,
                            random_states(sub, np.random.default_rng(7), SAMPLES))
    assert max(worst.values()) < RTOL, worst


def test_toml_tip_and_base_cut_the_chain(tmp_path: Path) -> None:
    sub = load_any(_with_chain(tmp_path, 'tip = "forearm"'))
    assert [link.name for link in sub.links] == ["base_shoulder", "upper_arm", "forearm"]
    sub = load_any(_with_chain(tmp_path, 'base = "upper_arm"'))
    assert [link.joint_name for link in sub.links] == ["elbow", "wrist_1", "wrist_2", "wrist_3"]


@pytest.mark.parametrize(("chain", "message"), [
    ('lock = { wrist_9 = 0.0 }', 'locked joint "wrist_9" is not a joint of the arm'),
    ('tip = "hand"', 'tip link "hand" is not a link of the arm'),
    ('base = "wrist3"\ntip = "forearm"', 'base link "wrist3" is not on the path'),
    ('lock = { wrist_2 = "x" }', '"lock" joint "wrist_2" must be a finite number'),
    ('root = "base"', 'unknown field "root"'),
])
def test_toml_selection_errors_name_the_link_or_joint(tmp_path: Path, chain: str,
                                                     message: str) -> None:
    with pytest.raises(derive.ArmError, match=message.replace("(", r"\(")):
        load_any(_with_chain(tmp_path, chain))


def test_load_arm_refuses_a_selection_it_cannot_cut(tmp_path: Path) -> None:
    with pytest.raises(derive.ArmError, match=r"\[chain\] selection"):
        derive.load_arm(_with_chain(tmp_path, "lock = { wrist_2 = 0.3 }"))
