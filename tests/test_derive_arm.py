"""Arm description: loading, round trip, and one test per invalid-input class (issue
Section 2). Each asserts the message names the file, the link and the field, and the bound."""

from __future__ import annotations

import math
import textwrap
from dataclasses import replace

import numpy as np
import pytest

import derive
from derive import ArmError, DHLink, PlanarLink
from derive.arm import shift_joint_zeros

PLANAR = """\
kind = "planar"
gravity = [0.0, -9.81, 0.0]

[[links]]
name = "upper"
length = 1.0
mass = 2.0
com = [0.5, 0.0]
inertia = 0.2

[[links]]
name = "lower"
length = 0.8
mass = 1.0
com = [0.4, 0.0]
inertia = 0.1
"""

DH = """\
kind = "dh"
gravity = [0.0, 0.0, -9.81]

[[links]]
joint = "revolute"
a = 0.0
alpha = 1.5707963267948966
d = 0.1
theta = 0.0
mass = 2.0
com = [0.0, 0.0, 0.05]
inertia = [[0.02, 0.0, 0.0], [0.0, 0.02, 0.0], [0.0, 0.0, 0.01]]

[[links]]
name = "slider"
joint = "prismatic"
a = 0.0
alpha = 0.0
d = 0.2
theta = 0.0
mass = 1.0
com = [0.0, 0.0, -0.1]
inertia = [[0.01, 0.0, 0.0], [0.0, 0.01, 0.0], [0.0, 0.0, 0.005]]
"""


def write(tmp_path, text, name="arm.toml"):
    path = tmp_path / name
    path.write_text(textwrap.dedent(text))
    return path


def problems_of(tmp_path, text):
    path = write(tmp_path, text)
    with pytest.raises(ArmError) as info:
        derive.load_arm(path)
    message = str(info.value)
    assert str(path) in message  # every message names the file
    # rmfc check sees the same problems
    assert derive.check_file(path) == list(info.value.problems)
    return message


def test_valid_files_load(tmp_path):
    planar = derive.load_arm(write(tmp_path, PLANAR, "p.toml"))
    assert planar.kind == "planar" and planar.n == 2
    assert planar.links[0] == PlanarLink(1.0, 2.0, (0.5, 0.0), 0.2, name="upper")
    dh = derive.load_arm(write(tmp_path, DH, "d.toml"))
    assert dh.joint_types == ("revolute", "prismatic")
    assert isinstance(dh.links[1], DHLink) and dh.links[1].name == "slider"


@pytest.mark.parametrize("name", ["paper_2link", "paper_2link_nominal", "planar_3link",
                                  "ur5_like"])
def test_shipped_arms_are_valid_and_round_trip(name):
    arm = derive.shipped_arm(name)
    assert arm.name == name
    assert derive.arm_from_mapping(derive.arm_to_mapping(arm)) == arm
    assert {"paper_2link", "paper_2link_nominal", "planar_3link", "ur5_like"} <= set(
        derive.shipped_arms())


def test_ur5_like_is_six_dof_spatial():
    arm = derive.shipped_arm("ur5_like")
    assert arm.kind == "dh" and arm.n == 6
    assert any(link.inertia[0][1] != 0 or link.inertia[1][2] != 0 for link in arm.links)


def test_dataclass_equals_file_and_is_normalised():
    arm = derive.Arm(kind="planar", gravity=[0, -9.81, 0], links=[
        PlanarLink(length=1, mass=2, com=[0.5, 0], inertia=0.2, name="upper"),
        PlanarLink(length=0.8, mass=1, com=(0.4, 0.0), inertia=0.1, name="lower")])
    assert arm.gravity == (0.0, -9.81, 0.0) and isinstance(arm.links, tuple)
    assert arm.links[0].com == (0.5, 0.0)
    assert hash(arm) == hash(derive.arm_from_mapping(derive.arm_to_mapping(arm)))


# --- one test per invalid-input class ------------------------------------------------------
def test_missing_field(tmp_path):
    msg = problems_of(tmp_path, PLANAR.replace("mass = 1.0\n", ""))
    assert "link 2 ('lower')" in msg and 'missing field "mass"' in msg


def test_missing_top_level_field(tmp_path):
    msg = problems_of(tmp_path, PLANAR.replace('gravity = [0.0, -9.81, 0.0]\n', ""))
    assert 'missing field "gravity"' in msg


def test_unknown_field(tmp_path):
    msg = problems_of(tmp_path, PLANAR.replace("mass = 2.0", "mass = 2.0\nmas = 3.0"))
    assert "link 1 ('upper')" in msg and 'unknown field "mas"' in msg


def test_wrong_type(tmp_path):
    msg = problems_of(tmp_path, PLANAR.replace("mass = 2.0", 'mass = "heavy"'))
    assert "link 1 ('upper')" in msg and 'field "mass" must be a number' in msg
    msg = problems_of(tmp_path, DH.replace("com = [0.0, 0.0, 0.05]", "com = [0.0, 0.05]"))
    assert "link 1" in msg and 'field "com" must be a list of 3 numbers' in msg
    msg = problems_of(tmp_path, DH.replace("mass = 1.0", "mass = true"))
    assert "link 2 ('slider')" in msg and 'field "mass" must be a number' in msg


@pytest.mark.parametrize("literal", ["nan", "inf", "-inf"])
def test_non_finite_number(tmp_path, literal):
    msg = problems_of(tmp_path, PLANAR.replace("length = 0.8", f"length = {literal}"))
    assert "link 2 ('lower')" in msg and 'field "length" must be finite' in msg
    msg = problems_of(tmp_path, DH.replace("d = 0.2", f"d = {literal}"))
    assert "link 2 ('slider')" in msg and 'field "d" must be finite' in msg


@pytest.mark.parametrize("mass", ["0.0", "-1.5"])
def test_mass_not_positive(tmp_path, mass):
    msg = problems_of(tmp_path, PLANAR.replace("mass = 1.0", f"mass = {mass}"))
    assert "link 2 ('lower')" in msg and 'field "mass" must be > 0' in msg


def test_negative_length(tmp_path):
    msg = problems_of(tmp_path, PLANAR.replace("length = 1.0", "length = -1.0"))
    assert "link 1 ('upper')" in msg and 'field "length" must be >= 0' in msg


def test_negative_planar_inertia(tmp_path):
    msg = problems_of(tmp_path, PLANAR.replace("inertia = 0.1", "inertia = -0.1"))
    assert "link 2 ('lower')" in msg and 'field "inertia" must be >= 0' in msg


def test_inertia_not_symmetric(tmp_path):
    bad = "inertia = [[0.01, 0.002, 0.0], [0.0, 0.01, 0.0], [0.0, 0.0, 0.005]]"
    msg = problems_of(tmp_path, DH.replace(
        "inertia = [[0.01, 0.0, 0.0], [0.0, 0.01, 0.0], [0.0, 0.0, 0.005]]", bad))
    assert "link 2 ('slider')" in msg and 'field "inertia" must be symmetric' in msg


def test_inertia_not_positive_semidefinite(tmp_path):
    bad = "inertia = [[0.01, 0.0, 0.0], [0.0, -0.01, 0.0], [0.0, 0.0, 0.005]]"
    msg = problems_of(tmp_path, DH.replace(
        "inertia = [[0.01, 0.0, 0.0], [0.0, 0.01, 0.0], [0.0, 0.0, 0.005]]", bad))
    assert "link 2 ('slider')" in msg and "must be positive semidefinite" in msg


def test_inertia_violates_triangle_inequality(tmp_path):
    # principal moments 0.01, 0.01, 0.03: positive definite, but 0.03 > 0.01 + 0.01
    bad = "inertia = [[0.01, 0.0, 0.0], [0.0, 0.01, 0.0], [0.0, 0.0, 0.03]]"
    msg = problems_of(tmp_path, DH.replace(
        "inertia = [[0.01, 0.0, 0.0], [0.0, 0.01, 0.0], [0.0, 0.0, 0.005]]", bad))
    assert "link 2 ('slider')" in msg and "triangle inequality" in msg


def test_inertia_tolerances_accept_rounded_matrices():
    # symmetric to 1e-12 relative (typed/rotated in double) and a thin rod (I_max = sum)
    inertia = ((0.02, 1e-14, 0.0), (0.0, 0.02, 0.0), (0.0, 0.0, 0.04))
    link = DHLink("revolute", 0.0, 0.0, 0.0, 0.0, 1.0, (0.0, 0.0, 0.0), inertia)
    derive.Arm(kind="dh", links=(link,), gravity=(0.0, 0.0, -9.81))


def test_unknown_joint_type(tmp_path):
    msg = problems_of(tmp_path, DH.replace('joint = "prismatic"', 'joint = "helical"'))
    assert "link 2 ('slider')" in msg and "unknown joint type 'helical'" in msg
    msg = problems_of(tmp_path, PLANAR.replace("length = 0.8", 'length = 0.8\njoint = "prismatic"'))
    assert "link 2 ('lower')" in msg and "unknown joint type 'prismatic'" in msg


def test_unknown_kind(tmp_path):
    msg = problems_of(tmp_path, PLANAR.replace('kind = "planar"', 'kind = "scara"'))
    assert 'field "kind" unknown arm kind' in msg


def test_zero_links(tmp_path):
    msg = problems_of(tmp_path, 'kind = "planar"\ngravity = [0.0, -9.81, 0.0]\nlinks = []\n')
    assert "zero links" in msg


def test_duplicate_names(tmp_path):
    msg = problems_of(tmp_path, PLANAR.replace('name = "lower"', 'name = "upper"'))
    assert "link 2 ('upper')" in msg and "duplicate name 'upper'" in msg and "link 1" in msg
    text = PLANAR.replace('name = "upper"', 'name = "upper"\njoint_name = "j"').replace(
        'name = "lower"', 'name = "lower"\njoint_name = "j"')
    msg = problems_of(tmp_path, text)
    assert 'field "joint_name" duplicate name' in msg


@pytest.mark.parametrize("bad", ["2nd", "fore arm", "class", ""])
def test_name_not_identifier(tmp_path, bad):
    msg = problems_of(tmp_path, PLANAR.replace('name = "lower"', f'name = "{bad}"'))
    assert "link 2" in msg and 'field "name" must be a valid identifier' in msg


def test_not_toml_and_missing_file(tmp_path):
    msg = problems_of(tmp_path, "kind = planar\n")
    assert "not valid TOML" in msg
    with pytest.raises(ArmError, match="file not found"):
        derive.load_arm(tmp_path / "none.toml")


def test_all_problems_reported_at_once(tmp_path):
    text = PLANAR.replace("mass = 2.0", "mass = -2.0").replace("length = 0.8", "length = -1.0")
    text = text.replace("inertia = 0.1", "inertia = nan").replace('"lower"', '"lower arm"')
    path = write(tmp_path, text)
    problems = derive.check_file(path)
    assert len(problems) == 4
    fields = sorted(p.split('field "')[1].split('"')[0] for p in problems)
    assert fields == ["inertia", "length", "mass", "name"]


def test_dataclass_validation_names_link_and_field():
    good = derive.paper_arm()
    bad_link = replace(good.links[1], mass=-1.0)
    with pytest.raises(ArmError) as info:
        derive.Arm(kind="planar", links=(good.links[0], bad_link), gravity=good.gravity)
    msg = str(info.value)
    assert "<Arm dataclass>" in msg and "link 2 ('link2')" in msg and '"mass" must be > 0' in msg
    with pytest.raises(ArmError, match='field "alpha" must be finite'):
        derive.Arm(kind="dh", gravity=(0, 0, -9.81), links=(DHLink(
            "revolute", 0.0, math.nan, 0.0, 0.0, 1.0, (0, 0, 0),
            ((1, 0, 0), (0, 1, 0), (0, 0, 1))),))
    with pytest.raises(ArmError, match="must be a list of 3 numbers"):
        derive.Arm(kind="planar", links=good.links, gravity=(0.0, -9.81))
    with pytest.raises(ArmError, match="zero links"):
        derive.Arm(kind="planar", links=(), gravity=good.gravity)


def test_derive_rejects_non_arm_cleanly():
    with pytest.raises(ArmError, match="needs a derive.Arm"):
        derive.derive_dynamics({"kind": "planar"})


def test_dataclass_accepts_numpy_values():
    import numpy as np

    arm = derive.Arm(kind="dh", gravity=np.array([0.0, 0.0, -9.81]), links=[DHLink(
        "prismatic", np.float64(0.1), 0.0, 0.2, 0.0, np.float32(2.0), np.zeros(3),
        np.eye(3) * 0.01)])
    assert arm.links[0].inertia == ((0.01, 0.0, 0.0), (0.0, 0.01, 0.0), (0.0, 0.0, 0.01))
    assert type(arm.links[0].mass) is float and arm.gravity == (0.0, 0.0, -9.81)


# --- arms made from arms (issue 12) -----------------------------------------------------------


def test_shifted_dh_joint_zeros_give_the_same_dynamics() -> None:
    """H, g and the forward dynamics of ur5_like measured from zeros c, at q', equal the
    original's at q' + c (a DH joint's zero goes into theta); ranges move alike."""
    arm = derive.shipped_arm("ur5_like")
    zeros = (0.3, -1.1, 0.0, 2.0, -0.4, 0.7)
    shifted = shift_joint_zeros(arm, zeros)
    assert [link.theta for link in shifted.links] == pytest.approx(
        [link.theta + c for link, c in zip(arm.links, zeros, strict=True)])
    a, b = derive.derive_dynamics(arm), derive.derive_dynamics(shifted)
    rng = np.random.default_rng(11)
    for _ in range(3):
        q, qd, tau = rng.uniform(-1, 1, (3, 6))
        assert np.allclose(b.mass_matrix(q), a.mass_matrix(q + zeros), rtol=1e-12, atol=1e-13)
        assert np.allclose(b.gravity(q), a.gravity(q + zeros), rtol=1e-12, atol=1e-12)
        assert np.allclose(b.forward_dynamics(q, qd, tau), a.forward_dynamics(q + zeros, qd, tau),
                           rtol=1e-10, atol=1e-10)


def test_planar_joint_zero_cannot_move() -> None:
    arm = derive.paper_arm()
    assert shift_joint_zeros(arm, (0.0, 0.0)) == arm
    with pytest.raises(derive.ArmError, match="link 2: a planar chain has no joint offset"):
        shift_joint_zeros(arm, (0.0, 0.5))
