"""derive against Pinocchio (the independent oracle, `derive.pinocchio_model`): every serial
arm among example-robot-data's UR, Panda (arm to its flange, fingers locked) and double-
pendulum URDFs and the shipped arms, at random states within the limits, to 1e-9 relative;
and the chain selection (`tip`, `base`, `lock`, mimic and off-chain joints) against
Pinocchio's reduced models, with the errors that name what is wrong."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import derive
from derive.pinocchio_model import PinocchioArm, random_states, relative_errors, robots_dir
from derive.urdf import load_urdf, read_urdf
from tests.conftest import require

require("pinocchio")
ROBOTS = robots_dir()
RTOL = 1e-9
SAMPLES = 5
needs_robots = pytest.mark.skipif(ROBOTS is None, reason="example-robot-data is not installed")

UR = ["ur3_robot", "ur3_joint_limited_robot", "ur3_gripper", "ur5_robot",
      "ur5_joint_limited_robot", "ur5_gripper", "ur10_robot", "ur10_joint_limited_robot"]
PENDULUMS = ["double_pendulum", "double_pendulum_continuous", "double_pendulum_simple"]


def _robot(folder: str, name: str) -> Path:
    return ROBOTS / folder / "urdf" / f"{name}.urdf"


def _panda() -> Path:
    return _robot("panda_description", "panda")


def assert_matches(path: Path, seed: int = 0, **selection: object) -> derive.Arm:
    imp = read_urdf(path, **selection)
    reference = PinocchioArm.from_urdf(path, [j.name for j in imp.chain.joints],
                                       imp.arm.gravity, dict(imp.chain.locked))
    worst = relative_errors(derive.derive_dynamics(imp.arm), reference,
                            random_states(imp.arm, np.random.default_rng(seed), SAMPLES))
    assert max(worst.values()) < RTOL, worst
    return imp.arm


@needs_robots
@pytest.mark.parametrize("name", UR)
def test_ur_arms_match_pinocchio(name: str) -> None:
    assert assert_matches(_robot("ur_description", name)).n == 6


@needs_robots
@pytest.mark.parametrize("name", PENDULUMS)
def test_double_pendulums_match_pinocchio(name: str) -> None:
    assert assert_matches(_robot("double_pendulum_description", name)).n == 2


@needs_robots
def test_panda_to_its_flange_matches_the_reduced_model() -> None:
    # The fingers are off the chain to panda_link8: locked at 0 and merged into link 7, as
    # pinocchio.buildReducedModel does with the same joints.
    arm = assert_matches(_panda(), tip="panda_link8")
    assert arm.n == 7 and arm.links[-1].joint_name == "panda_joint7"
    imp = read_urdf(_panda(), tip="panda_link8")
    assert dict(imp.chain.locked) == {"panda_finger_joint1": 0.0, "panda_finger_joint2": 0.0}


@needs_robots
def test_panda_with_fingers_locked_open_matches_the_reduced_model() -> None:
    # The mimic joint (finger 2) is fixed too; a lock value moves finger 1's inertia.
    arm = assert_matches(_panda(), lock={"panda_finger_joint1": 0.03,
                                          "panda_finger_joint2": 0.03})
    assert arm.n == 7


@needs_robots
def test_panda_whole_is_a_chain_of_eight() -> None:
    # The mimic finger is fixed; the other finger stays a joint of the default chain.
    imp = read_urdf(_panda())
    assert imp.arm.n == 8 and imp.chain.joints[-1].name == "panda_finger_joint1"
    assert dict(imp.chain.locked) == {"panda_finger_joint2": 0.0}


@needs_robots
def test_talos_left_arm_loads() -> None:
    # Six <mimic> tags on fixed joints: no effect, not refused.
    path = ROBOTS / "talos_data" / "robots" / "talos_left_arm.urdf"
    arm = load_urdf(path)
    assert arm.n == 7 and all(link.range is not None for link in arm.links)


@needs_robots
def test_empty_urdf_says_what_is_missing() -> None:
    path = _robot("ur_description", "ur3")  # an empty <robot> in example-robot-data
    with pytest.raises(derive.ArmError, match="no <link> element"):
        load_urdf(path)


@pytest.mark.parametrize("name", ["paper_2link", "paper_2link_nominal", "planar_3link",
                                  "ur5_like"])
def test_shipped_arms_match_pinocchio(name: str) -> None:
    arm = derive.shipped_arm(name)
    worst = relative_errors(derive.derive_dynamics(arm), PinocchioArm.from_arm(arm),
                            random_states(arm, np.random.default_rng(5), SAMPLES))
    assert max(worst.values()) < RTOL, worst


# --- selection on a small tree ---------------------------------------------------------------

TREE = """<?xml version="1.0"?>
<robot name="tree">
  <link name="world"/>
  {links}
  <joint name="j1" type="revolute"><parent link="world"/><child link="a"/>
    <origin xyz="0 0 0.2"/><axis xyz="0 0 1"/><limit lower="-3" upper="3" effort="40" velocity="2"/>
  </joint>
  <joint name="j2" type="revolute"><parent link="a"/><child link="b"/>
    <origin xyz="0.3 0 0.1" rpy="1.5707963267948966 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-3" upper="3" effort="30" velocity="2"/></joint>
  <joint name="j3" type="revolute"><parent link="b"/><child link="c"/>
    <origin xyz="0.4 0 0"/><axis xyz="0 0 1"/>
    <limit lower="0.5" upper="2" effort="20" velocity="2"/></joint>
  <joint name="side" type="revolute"><parent link="a"/><child link="s"/>
    <origin xyz="0 0.1 0" rpy="0.2 0 0"/><axis xyz="1 0 0"/>
    <limit lower="-1" upper="1" effort="5" velocity="1"/></joint>
  <joint name="side_mimic" type="revolute"><parent link="s"/><child link="t"/>
    <origin xyz="0 0.1 0"/><axis xyz="0 1 0"/><mimic joint="side"/>
    <limit lower="-1" upper="1" effort="5" velocity="1"/></joint>
  <joint name="tag" type="fixed"><parent link="c"/><child link="tool"/>
    <origin xyz="0.1 0 0"/><mimic joint="j3"/></joint>
</robot>
"""
INERTIAL = ('<link name="{}"><inertial><origin xyz="0.05 0.01 0.02" rpy="0.1 0.2 0.3"/>'
            '<mass value="{}"/><inertia ixx="0.02" ixy="0.001" ixz="0" iyy="0.03" iyz="0.002" '
            'izz="0.025"/></inertial></link>')


def _tree(tmp_path: Path) -> Path:
    links = "".join(INERTIAL.format(name, mass) for name, mass in
                    (("a", 2.0), ("b", 1.5), ("c", 1.0), ("s", 0.5), ("t", 0.3), ("tool", 0.2)))
    path = tmp_path / "tree.urdf"
    path.write_text(TREE.format(links=links))
    return path


def test_branch_is_refused_with_the_link_and_a_way_out(tmp_path: Path) -> None:
    with pytest.raises(derive.ArmError) as info:
        load_urdf(_tree(tmp_path))
    for word in ('link "a" branches', '"j2"', '"side"', "--tip", "--lock"):
        assert word in str(info.value)


@pytest.mark.parametrize("selection", [
    {"tip": "c"}, {"tip": "tool"}, {"lock": {"side": 0.4}}, {"tip": "c", "base": "a"},
    {"tip": "c", "lock": {"j3": None, "side": -0.3}}, {"tip": "s"}])
def test_selection_matches_pinocchio_reduced_model(tmp_path: Path, selection: dict) -> None:
    # Off-chain and mimic joints are fixed (default 0, or the middle of the range: j3's
    # range [0.5, 2] gives 1.25), their links merged; the fixed joint's <mimic> is ignored.
    arm = assert_matches(_tree(tmp_path), **selection)
    imp = read_urdf(_tree(tmp_path), **selection)
    if "j3" in dict(imp.chain.locked):
        assert dict(imp.chain.locked)["j3"] == (1.25 if selection.get("lock", {}).get("j3")
                                                is None else selection["lock"]["j3"])
    assert arm.n == len(imp.chain.joints)


@pytest.mark.parametrize(("selection", "words"), [
    ({"tip": "nowhere"}, ['tip link "nowhere" is not a link']),
    ({"tip": "c", "base": "ghost"}, ['base link "ghost" is not a link']),
    ({"tip": "c", "base": "s"}, ['base link "s" is not on the path', '"c"', "not a chain"]),
    ({"tip": "c", "lock": {"nojoint": 0.0}}, ['locked joint "nojoint" is not a joint']),
    ({"tip": "c", "lock": {"tag": 0.0}}, ['locked joint "tag" is a fixed joint']),
    ({"tip": "a", "lock": {"j1": 0.0}}, ["nothing moves", '"a"']),
])
def test_selection_errors_name_the_link_or_joint(tmp_path: Path, selection: dict,
                                                 words: list[str]) -> None:
    with pytest.raises(derive.ArmError) as info:
        load_urdf(_tree(tmp_path), **selection)
    for word in words:
        assert word in str(info.value), str(info.value)


def test_limits_reach_the_arm(tmp_path: Path) -> None:
    arm = load_urdf(_tree(tmp_path), tip="c")
    assert [link.range for link in arm.links] == [(-3.0, 3.0), (-3.0, 3.0), (0.5, 2.0)]
    assert [link.effort for link in arm.links] == [40.0, 30.0, 20.0]
    assert [link.velocity for link in arm.links] == [2.0, 2.0, 2.0]
