"""URDF import (derive/urdf.py): exact round trips of shipped arms, fixed-joint merging, and
the refusals (branched trees, closed chains, unsupported joints) with clear messages."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

import derive
from derive.arm import arm_from_mapping, arm_to_mapping
from derive.urdf import arm_to_urdf, combine, dh_frames, load_any, load_urdf, read_urdf

TOL = 1e-10


def _max_difference(a: derive.Arm, b: derive.Arm, samples: int = 6) -> float:
    """Largest |difference| of H, C qd and g at random states."""
    da, db = derive.derive_dynamics(a), derive.derive_dynamics(b)
    rng = np.random.default_rng(1)
    worst = 0.0
    for _ in range(samples):
        q, qd = rng.uniform(-3, 3, a.n), rng.uniform(-3, 3, a.n)
        worst = max(worst,
                    float(np.abs(da.mass_matrix(q) - db.mass_matrix(q)).max()),
                    float(np.abs(da.coriolis(q, qd) - db.coriolis(q, qd)).max()),
                    float(np.abs(da.gravity(q) - db.gravity(q)).max()))
    return worst


def _write(tmp_path: Path, text: str, name: str = "arm.urdf") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


@pytest.mark.parametrize("kind", ["frames", "dh"])
@pytest.mark.parametrize("name", ["paper_2link", "planar_3link", "ur5_like"])
def test_shipped_arm_round_trip(tmp_path: Path, name: str, kind: str) -> None:
    arm = derive.shipped_arm(name)
    imported = load_urdf(_write(tmp_path, arm_to_urdf(arm)), kind=kind)
    assert imported.kind == kind and imported.n == arm.n
    assert _max_difference(arm, imported) < TOL


def test_prismatic_and_tilted_gravity_round_trip(tmp_path: Path) -> None:
    # A spatial arm with a prismatic joint and gravity not along any base axis.
    data = arm_to_mapping(derive.shipped_arm("ur5_like"))
    data["links"] = data["links"][:2] + [
        dict(data["links"][2], joint="prismatic", d=0.05, theta=0.3)]
    data["name"] = "spatial3p"
    data["gravity"] = [0.0, 9.81 * math.sin(0.1), -9.81 * math.cos(0.1)]
    arm = arm_from_mapping(data)
    imp = read_urdf(_write(tmp_path, arm_to_urdf(arm, limits=[(-1, 1), None, (-0.2, 0.3)])))
    assert imp.arm.joint_types == ("revolute", "revolute", "prismatic")
    assert imp.limits == ((-1.0, 1.0), None, (-0.2, 0.3))  # the second joint is continuous
    assert np.isclose(np.linalg.norm(imp.arm.gravity), 9.81)
    assert _max_difference(arm, imp.arm) < TOL


def test_dh_frames_reproduce_dh_parameters() -> None:
    # Axis lines of a DH chain at q = 0 give back its (a, alpha, d) exactly.
    arm = derive.shipped_arm("ur5_like")
    t, points, axes = np.eye(4), [], []
    for link in arm.links:
        points.append(t[:3, 3].copy())
        axes.append(t[:3, 2].copy())
        ct, st = math.cos(link.theta), math.sin(link.theta)
        ca, sa = math.cos(link.alpha), math.sin(link.alpha)
        t = t @ np.array([[ct, -st * ca, st * sa, link.a * ct], [st, ct * ca, -ct * sa,
                          link.a * st], [0, sa, ca, link.d], [0, 0, 0, 1]])
    frames = dh_frames(points, axes)
    for link, (a, alpha, d, _theta) in zip(arm.links[:-1], frames.params[:-1], strict=False):
        # DH leaves the sign of the common normal free: (a, alpha) may come back as
        # (-a, -alpha) with theta turned by pi.
        assert abs(abs(a) - abs(link.a)) < TOL and abs(d - link.d) < TOL
        assert abs(abs(alpha) - abs(link.alpha)) < TOL


# --- fixed joints ---------------------------------------------------------------------------

LINK = ('<link name="{name}"><inertial><origin xyz="{xyz}" rpy="{rpy}"/><mass value="{m}"/>'
        '<inertia ixx="{i[0]!r}" ixy="{i[1]!r}" ixz="{i[2]!r}" iyy="{i[3]!r}" iyz="{i[4]!r}" '
        'izz="{i[5]!r}"/></inertial></link>')
JOINT = ('<joint name="{name}" type="{type}"><parent link="{parent}"/><child link="{child}"/>'
         '<origin xyz="{xyz}" rpy="{rpy}"/><axis xyz="{axis}"/>{extra}</joint>')


def _link(name: str, m: float = 1.0, xyz: str = "0 0 0", rpy: str = "0 0 0",
          i: tuple = (0.01, 0.02, 0.025)) -> str:
    """A link; i = principal moments (3) or the six entries ixx ixy ixz iyy iyz izz."""
    six = i if len(i) == 6 else (i[0], 0.0, 0.0, i[1], 0.0, i[2])
    return LINK.format(name=name, m=m, xyz=xyz, rpy=rpy, i=six)


def _joint(name: str, parent: str, child: str, type: str = "revolute", xyz: str = "0 0 0",
           rpy: str = "0 0 0", axis: str = "0 0 1", extra: str = "") -> str:
    if type in ("revolute", "prismatic") and not extra:
        extra = '<limit lower="-2" upper="2" effort="10" velocity="5"/>'
    return JOINT.format(name=name, type=type, parent=parent, child=child, xyz=xyz, rpy=rpy,
                        axis=axis, extra=extra)


def _robot(*parts: str) -> str:
    return '<?xml version="1.0"?><robot name="test">' + "".join(parts) + "</robot>"


def test_fixed_joints_are_merged_into_their_body(tmp_path: Path) -> None:
    # Body 2 = link "b" + a tool fixed to it + a sensor fixed to the tool: import must equal
    # one link with the combined mass, com and inertia (parallel-axis theorem).
    parts = [
        _link("base"), _link("a", 2.0, "0.3 0 0"), _link("b", 1.0, "0.2 0 0", "0.1 0.2 0.3"),
        _link("tool", 0.5, "0.05 0 0.01", i=(0.001, 0.002, 0.002)),
        _link("sensor", 0.2, "0 0.02 0", i=(0.0005, 0.0005, 0.0008)),
        _joint("j1", "base", "a", axis="0 1 0"),
        _joint("j2", "a", "b", type="continuous", xyz="0.6 0 0", axis="0 1 0"),
        _joint("fix_tool", "b", "tool", type="fixed", xyz="0.4 0 0", rpy="0 0 0.5"),
        _joint("fix_sensor", "tool", "sensor", type="fixed", xyz="0 0 0.1"),
    ]
    merged = read_urdf(_write(tmp_path, _robot(*parts)))
    assert merged.chain.bodies[1].links == ("b", "tool", "sensor")
    body = merged.chain.bodies[1]
    # The same body written as one link b (whose frame sits at x = 0.6 with root axes).
    com = " ".join(repr(v - o) for v, o in zip(body.com, (0.6, 0.0, 0.0), strict=True))
    inertia = np.asarray(body.inertia)
    six = tuple(float(inertia[r, c]) for r, c in ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2)))
    single = _robot(
        _link("base"), _link("a", 2.0, "0.3 0 0"), _link("b", body.mass, com, i=six),
        _joint("j1", "base", "a", axis="0 1 0"),
        _joint("j2", "a", "b", type="continuous", xyz="0.6 0 0", axis="0 1 0"))
    assert _max_difference(merged.arm, load_urdf(_write(tmp_path, single, "one.urdf"))) < TOL
    assert body.mass == pytest.approx(1.7)


def test_combine_parallel_axis() -> None:
    m, c, i = combine([(1.0, np.array([1.0, 0, 0]), np.zeros((3, 3))),
                       (1.0, np.array([-1.0, 0, 0]), np.zeros((3, 3)))])
    assert m == 2 and np.allclose(c, 0) and np.allclose(np.diag(i), [0, 2, 2])


def test_load_any_dispatches_on_suffix(tmp_path: Path) -> None:
    arm = derive.shipped_arm("planar_3link")
    urdf = load_any(_write(tmp_path, arm_to_urdf(arm), "x.URDF"))
    assert urdf.kind == "frames" and urdf.n == 3  # a URDF keeps its own frames
    toml = load_any(derive.arm.ARMS_DIR / "planar_3link.toml")
    assert toml == arm


# --- refusals -------------------------------------------------------------------------------

BASE = [_link("base"), _link("a"), _link("b"), _link("c")]


@pytest.mark.parametrize(("parts", "words"), [
    ([_joint("j1", "base", "a"), _joint("j2", "a", "b"), _joint("j3", "a", "c")],
     ['link "a" branches', '"j2"', '"j3"', "serial chains"]),
    ([_joint("j1", "base", "a"), _joint("j2", "a", "b"), _joint("j3", "base", "b")],
     ['link "b" is the child of joints', "closed chains"]),
    ([_joint("j1", "base", "a", type="floating"), _joint("j2", "a", "b"),
      _joint("j3", "b", "c")], ['joint "j1"', "unsupported joint type 'floating'"]),
    ([_joint("j1", "base", "a", type="planar"), _joint("j2", "a", "b"),
      _joint("j3", "b", "c")], ['joint "j1"', "unsupported joint type 'planar'"]),
    ([_joint("j1", "base", "a"), _joint("j2", "a", "b", axis="0 0 0"),
      _joint("j3", "b", "c")], ['joint "j2"', "axis", "non-zero"]),
    ([_joint("j1", "base", "a"), _joint("j2", "a", "ghost"), _joint("j3", "b", "c")],
     ['child link "ghost" is not defined']),
    ([_joint("j1", "base", "a", type="fixed"), _joint("j2", "a", "b", type="fixed"),
      _joint("j3", "b", "c", type="fixed")], ["nothing moves"]),
    ([_joint("j1", "base", "a"), _joint("j2", "a", "b")], ["2 root links", "c"]),
])
def test_refusals_name_the_problem(tmp_path: Path, parts: list[str], words: list[str]) -> None:
    path = _write(tmp_path, _robot(*BASE, *parts))
    with pytest.raises(derive.ArmError) as info:
        load_urdf(path)
    for word in words:
        assert word in str(info.value), str(info.value)
    assert str(path) in str(info.value)


def test_fixed_branch_is_allowed_and_massless_body_loads(tmp_path: Path) -> None:
    # A fixed side branch (a camera on link a) is merged, not refused as a branch.
    ok = _robot(*BASE, _link("camera", 0.1), _joint("j1", "base", "a"),
                _joint("j2", "a", "b"), _joint("j3", "b", "c"),
                _joint("cam", "a", "camera", type="fixed", xyz="0 0.1 0"))
    assert load_urdf(_write(tmp_path, ok)).n == 3
    # A massless moving link whose joint gets inertia from the next link (Pinocchio loads it,
    # H is positive definite): loaded, with H(q) = the closed form of the two-link chain.
    massless = _robot(_link("base"), "<link name=\"a\"/>", _link("b", 2.0, "0.5 0 0"),
                      _joint("j1", "base", "a"), _joint("j2", "a", "b", xyz="1 0 0"))
    arm = load_urdf(_write(tmp_path, massless, "massless.urdf"))
    assert arm.links[0].mass == 0.0
    q2 = 0.7
    h = derive.derive_dynamics(arm).mass_matrix([0.3, q2])
    izz, m, r = 0.025, 2.0, np.array([1 + 0.5 * math.cos(q2), 0.5 * math.sin(q2)])
    assert h[0, 0] == pytest.approx(izz + m * float(r @ r), rel=1e-12)
    assert h[1, 1] == pytest.approx(izz + m * 0.25, rel=1e-12)
    assert np.all(np.linalg.eigvalsh(h) > 0)


def test_unreadable_files(tmp_path: Path) -> None:
    with pytest.raises(derive.ArmError, match="file not found"):
        load_urdf(tmp_path / "missing.urdf")
    with pytest.raises(derive.ArmError, match="not a readable URDF file"):
        load_urdf(_write(tmp_path, "<robot name='x'><link name='a'>", "broken.urdf"))


# --- an independent check on general frames -------------------------------------------------


def _independent_h_g(path: Path, q: np.ndarray, gravity: np.ndarray) -> tuple:
    """H(q) and g(q) from yourdfpy's own forward kinematics (its scene graph), with the
    velocity Jacobians by central differences: independent of the DH conversion."""
    import yourdfpy

    urdf = yourdfpy.URDF.load(str(path), build_scene_graph=True, load_meshes=False)
    links = {link.name: link for link in urdf.robot.links if link.inertial is not None
             and link.inertial.mass}

    def bodies(qq: np.ndarray) -> list:
        urdf.update_cfg(qq)
        out = []
        for name, link in links.items():
            t = urdf.get_transform(name) @ link.inertial.origin
            out.append((link.inertial.mass, t[:3, 3].copy(), t[:3, :3].copy(),
                        np.asarray(link.inertial.inertia, float)))
        return out

    n, h = len(q), 1e-6
    at = bodies(q)
    plus = [bodies(q + h * np.eye(n)[j]) for j in range(n)]
    minus = [bodies(q - h * np.eye(n)[j]) for j in range(n)]
    H, g = np.zeros((n, n)), np.zeros(n)
    for b, (m, _, rot, inertia) in enumerate(at):
        jv = np.column_stack([(plus[j][b][1] - minus[j][b][1]) / (2 * h) for j in range(n)])
        jw = []
        for j in range(n):
            w = (plus[j][b][2] - minus[j][b][2]) / (2 * h) @ rot.T  # skew(omega_j)
            jw.append([w[2, 1], w[0, 2], w[1, 0]])
        jw = np.array(jw).T
        iw = rot @ inertia @ rot.T
        H += m * jv.T @ jv + jw.T @ iw @ jw
        g -= m * jv.T @ gravity
    return H, g


def test_general_frames_match_independent_kinematics(tmp_path: Path) -> None:
    # Axes along x, y and a skew direction, rpy offsets, a prismatic joint, an inertial
    # origin with rpy, a fixed tool: nothing DH-shaped.
    parts = [
        _link("base"), _link("a", 2.0, "0.1 0.05 0.2", "0.3 -0.2 0.1", (0.02, 0.03, 0.04)),
        _link("b", 1.5, "0.2 0 0.01", "0 0.4 0", (0.01, 0.012, 0.015)),
        _link("c", 0.8, "0 0.1 0.02", i=(0.004, 0.005, 0.006)),
        _link("d", 0.5, "0.03 0.01 0.05", "0.2 0.1 -0.3", (0.002, 0.0025, 0.003)),
        _link("tool", 0.3, "0.02 0 0", i=(0.001, 0.001, 0.0015)),
        _joint("j1", "base", "a", xyz="0 0 0.3", rpy="0.1 0 0", axis="0 0 1"),
        _joint("j2", "a", "b", xyz="0.2 0.1 0.1", rpy="0 0.5 0.2", axis="0 1 0"),
        _joint("j3", "b", "c", type="prismatic", xyz="0.4 0 0", rpy="0.3 0 0", axis="1 0 0"),
        _joint("j4", "c", "d", xyz="0.1 0.2 0", rpy="-0.4 0.2 0.7", axis="0.6 0 0.8"),
        _joint("fix", "d", "tool", type="fixed", xyz="0.1 0 0.05", rpy="0 0 1.0"),
    ]
    path = _write(tmp_path, _robot(*parts))
    gravity = np.array([0.0, 0.0, -9.81])
    dyn = derive.derive_dynamics(load_urdf(path), cache=False)
    rng = np.random.default_rng(3)
    for _ in range(3):
        q = rng.uniform(-1.5, 1.5, 4)
        q[2] = rng.uniform(-0.2, 0.2)  # the prismatic joint, metres
        H, g = _independent_h_g(path, q, gravity)
        assert np.abs(dyn.mass_matrix(q) - H).max() < 1e-6 * max(1.0, np.abs(H).max())
        assert np.abs(dyn.gravity(q) - g).max() < 1e-6 * max(1.0, np.abs(g).max())
