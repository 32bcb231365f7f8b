"""URDF import (and export) of serial chains: `load_urdf(path) -> Arm`.

A URDF file is read by `derive.urdf_xml` (the standard library's ElementTree; only the
kinematic and inertial elements, no meshes, so no mesh library is installed for it). Which
serial chain of the tree is used, and how every other link is merged into it (fixed joints,
joints off the chain, ``<mimic>`` and locked joints; ``tip``, ``base``, ``lock``):
`derive.urdf_chain`. Refused, with a message naming the file, the joint or link and the
reason: ``floating`` / ``planar`` / unknown joint types, free joints that branch (without a
``tip``), closed chains (a link that is the child of two joints), several roots, zero joint
axes, a selection that is not a chain, names that are not in the file.

The arm keeps the URDF's own frames (``kind = "frames"``: each joint's origin transform and
axis, each body's inertia in its link frame), as rigid-body libraries do: exact for parallel
and nearly parallel axes. ``kind="dh"`` converts to standard Denavit-Hartenberg form instead
(`derive.dh`), which is ill-conditioned for nearly parallel axes (a calibrated arm) and is
kept for arms that want a DH table. Joint limits (``<limit lower upper effort velocity>``)
reach the arm's links (``range``, ``effort``, ``velocity``).
"""

from __future__ import annotations

import io
import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .arm import Arm, ArmError, DHLink, FrameLink, PlanarLink, arm_from_mapping, read_arm_file
from .dh import SNAP, clean, dh_frames, matrix_rpy, perpendicular
from .dh import DHFrames as DHFrames  # re-exported
from .dh import rpy_matrix as rpy_matrix  # re-exported (URDF's rotation convention)
from .urdf_chain import MOVING, Body, ChainJoint, UrdfChain, motion, select
from .urdf_chain import combine as combine  # re-exported
from .urdf_xml import Robot, read_robot

# Gravity of an imported URDF in its root frame: URDF has no gravity element and ROS's
# convention is z up, so the default is 9.81 m/s^2 along -z.
DEFAULT_GRAVITY = (0.0, 0.0, -9.81)
# What a URDF becomes: its own frames (exact), or a standard-DH table (`derive.dh`).
URDF_KINDS = ("frames", "dh")
DEFAULT_KIND = "frames"
# Effort, velocity and prismatic range written by `arm_to_urdf` where the arm gives none
# (URDF requires them on revolute and prismatic joints): large enough never to bind.
UNLIMITED = 1e6


@dataclass(frozen=True)
class UrdfImport:
    """What `read_urdf` returns: the Arm, the joint limits and the parsed chain."""

    arm: Arm
    limits: tuple[tuple[float, float] | None, ...]
    chain: UrdfChain


# --- parsing and the chain --------------------------------------------------------------------


def _identifier(name: str, taken: set[str]) -> str:
    """A valid, unused Python identifier from a URDF name (they may contain '-', '/', ...)."""
    base = re.sub(r"\W", "_", name) or "link"
    if base[0].isdigit():
        base = "_" + base
    if base in {"False", "None", "True", "and", "as", "assert", "async", "await", "break",
                "class", "continue", "def", "del", "elif", "else", "except", "finally", "for",
                "from", "global", "if", "import", "in", "is", "lambda", "nonlocal", "not", "or",
                "pass", "raise", "return", "try", "while", "with", "yield"}:
        base += "_"
    out, k = base, 2
    while out in taken:
        out, k = f"{base}_{k}", k + 1
    taken.add(out)
    return out


def _parse(path: Path) -> Robot:
    """The chain elements of a file (`derive.urdf_xml`), or ArmError naming the file."""
    if not path.is_file():
        raise ArmError([f"{path}: file not found"])
    return read_robot(path)


def _inertial(link: object, pose: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """(mass, com, inertia about the com) of one link in the frame ``pose`` is given in."""
    inertial = link.inertial
    if inertial is None or not inertial.mass:
        return 0.0, pose[:3, 3].copy(), np.zeros((3, 3))
    t = pose @ inertial.origin
    rot = t[:3, :3]
    return float(inertial.mass), t[:3, 3].copy(), rot @ inertial.inertia @ rot.T


def _chain_joint(j: object, origin: np.ndarray, root_pose: np.ndarray) -> ChainJoint:
    """A chain joint from its URDF joint, origin in the previous body and root pose."""
    local = np.asarray(j.axis, float) / np.linalg.norm(j.axis)
    axis = root_pose[:3, :3] @ local
    lim, limits = j.limit, None
    if j.type != "continuous" and lim is not None and lim.lower is not None \
            and lim.upper is not None and lim.lower < lim.upper:
        limits = (float(lim.lower), float(lim.upper))
    return ChainJoint(j.name, MOVING[j.type], tuple(float(v) for v in root_pose[:3, 3]),
                      tuple(float(v) for v in axis / np.linalg.norm(axis)), limits,
                      origin=origin, local_axis=tuple(float(v) for v in local),
                      effort=None if lim is None or not lim.effort else float(lim.effort),
                      velocity=None if lim is None or not lim.velocity else float(lim.velocity))


def chain_of(robot: Robot, source: str, *, tip: str | None = None, base: str | None = None,
             lock: Mapping[str, float | None] | None = None, what: str = "URDF") -> UrdfChain:
    """The selected serial chain of a parsed URDF robot (`derive.urdf_chain`), every other
    link merged into its bodies; ArmError for what is not a serial chain."""
    root, chain, values, tip = select(robot, source, tip, base, dict(lock or {}), what)
    on_chain = {j.name: i for i, j in enumerate(chain, start=1)}
    link_by_name = {link.name: link for link in robot.links}
    children: dict[str, list] = {link.name: [] for link in robot.links}
    for j in robot.joints:
        children[j.parent].append(j)
    joints: list[ChainJoint | None] = [None] * len(chain)
    members: list[list[str]] = [[] for _ in range(len(chain) + 1)]
    parts: list[list[tuple]] = [[] for _ in range(len(chain) + 1)]
    frames = [np.eye(4)] * (len(chain) + 1)  # body frames in the root frame at q = 0
    # Walk the tree from the root with each link's pose in its body's frame: a chain joint
    # starts its body (the joint's child frame), any other joint keeps the current body.
    stack: list[tuple[str, np.ndarray, int]] = [(root, np.eye(4), 0)]
    tip_pose = None
    while stack:
        link, pose, body = stack.pop()
        if link == tip:
            tip_pose = pose.copy()
        members[body].append(link)
        parts[body].append(_inertial(link_by_name[link], pose))
        for j in children[link]:
            if j.name in on_chain:
                i = on_chain[j.name]
                origin = pose @ j.origin
                frames[i] = frames[body] @ origin
                joints[i - 1] = _chain_joint(j, origin, frames[i])
                stack.append((j.child, np.eye(4), i))
            else:
                stack.append((j.child, pose @ j.origin @ motion(j, values.get(j.name, 0.0)),
                              body))
    bodies = []
    for i in range(1, len(chain) + 1):
        mass, com, inertia = combine(parts[i])
        rot, origin = frames[i][:3, :3], frames[i][:3, 3]
        bodies.append(Body(members[i][0], tuple(members[i]), mass,
                           tuple(float(v) for v in rot @ com + origin),
                           tuple(tuple(float(v) for v in row) for row in rot @ inertia @ rot.T),
                           frame_com=tuple(float(v) for v in com),
                           frame_inertia=tuple(tuple(float(v) for v in row) for row in inertia)))
    return UrdfChain(str(robot.name), tuple(joints), tuple(bodies),
                     tuple(sorted(values.items())), tip=tip, tip_pose=tip_pose)


def _names(chain: UrdfChain) -> tuple[list[str], list[str]]:
    taken_links: set[str] = set()
    taken_joints: set[str] = set()
    return ([_identifier(b.name, taken_links) for b in chain.bodies],
            [_identifier(j.name, taken_joints) for j in chain.joints])


def _limit_fields(joint: ChainJoint) -> dict:
    out: dict = {} if joint.limits is None else {"range": list(joint.limits)}
    out.update({k: v for k, v in (("effort", joint.effort), ("velocity", joint.velocity))
                if v is not None})
    return out


def _frames_links(chain: UrdfChain) -> list[dict]:
    """The links of a chain in URDF form (kind "frames")."""
    link_names, joint_names = _names(chain)
    links = []
    for joint, body, lname, jname in zip(chain.joints, chain.bodies, link_names, joint_names,
                                         strict=True):
        inertia = np.asarray(body.frame_inertia)
        links.append({
            "joint": joint.joint, "xyz": [float(v) for v in joint.origin[:3, 3]],
            "rpy": [float(v) for v in matrix_rpy(joint.origin[:3, :3])],
            "axis": list(joint.local_axis), "mass": body.mass, "com": list(body.frame_com),
            "inertia": [[float(v) for v in row] for row in 0.5 * (inertia + inertia.T)],
            "name": lname, "joint_name": jname, **_limit_fields(joint)})
    return links


def _dh_links(chain: UrdfChain) -> tuple[list[dict], np.ndarray]:
    """The links of a chain in standard DH form, and the DH base rotation (`derive.dh`)."""
    frames = dh_frames([j.point for j in chain.joints], [j.axis for j in chain.joints])
    link_names, joint_names = _names(chain)
    links = []
    for i, (joint, body) in enumerate(zip(chain.joints, chain.bodies, strict=True)):
        a, alpha, d, theta = frames.params[i]
        rot, origin = frames.rotations[i + 1], frames.origins[i + 1]
        com = clean(rot.T @ (np.asarray(body.com) - origin))
        com = np.where(np.abs(com) < SNAP, 0.0, com) + 0.0
        inertia = clean(rot.T @ np.asarray(body.inertia) @ rot)
        inertia = 0.5 * (inertia + inertia.T)
        links.append({
            "joint": joint.joint, "a": a, "alpha": alpha, "d": d, "theta": theta,
            "mass": body.mass, "com": [float(v) for v in com],
            "inertia": [[float(v) for v in row] for row in inertia],
            "name": link_names[i], "joint_name": joint_names[i], **_limit_fields(joint)})
    return links, frames.rotations[0]


def chain_to_mapping(chain: UrdfChain, gravity: Sequence[float] = DEFAULT_GRAVITY,
                     kind: str = DEFAULT_KIND) -> dict:
    """The derive arm mapping of a chain (``kind`` "frames" or "dh"); gravity given in the
    URDF root frame."""
    if kind == "dh":
        links, base = _dh_links(chain)
        g0 = clean(base.T @ np.asarray(gravity, float))
    else:
        links, g0 = _frames_links(chain), np.asarray(gravity, float)
    out = {"kind": kind, "gravity": [float(v) for v in g0], "links": links}
    name = re.sub(r"\W", "_", chain.name)
    if name and name.isidentifier():
        out["name"] = name
    return out


def read_urdf(path: str | Path, gravity: Sequence[float] = DEFAULT_GRAVITY, *,
              tip: str | None = None, base: str | None = None,
              lock: Mapping[str, float | None] | None = None,
              kind: str = DEFAULT_KIND) -> UrdfImport:
    """Parse a URDF serial chain: the Arm, joint limits and the parsed chain.

    ``gravity``: the gravitational acceleration in the URDF root frame (default -9.81 z);
    ``tip``, ``base``, ``lock``: the chain's selection (`derive.urdf_chain`); ``kind``:
    "frames" (the URDF's own frames, default) or "dh". Raises ArmError naming the file and
    the joint or link at fault."""
    path = Path(path)
    g = np.asarray(gravity, float)
    if g.shape != (3,) or not np.all(np.isfinite(g)):
        raise ArmError([f"gravity must be 3 finite numbers, got {gravity!r}"])
    if kind not in URDF_KINDS:
        raise ArmError([f"kind must be one of {', '.join(URDF_KINDS)}, got {kind!r}"])
    chain = chain_of(_parse(path), str(path), tip=tip, base=base, lock=lock)
    arm = arm_from_mapping(chain_to_mapping(chain, g, kind), str(path))
    return UrdfImport(arm, tuple(j.limits for j in chain.joints), chain)


def load_urdf(path: str | Path, gravity: Sequence[float] = DEFAULT_GRAVITY, *,
              tip: str | None = None, base: str | None = None,
              lock: Mapping[str, float | None] | None = None,
              kind: str = DEFAULT_KIND) -> Arm:
    """Read a URDF serial chain as a derive Arm (see `read_urdf` and the module docstring)."""
    return read_urdf(path, gravity, tip=tip, base=base, lock=lock, kind=kind).arm


def select_arm(arm: Arm, source: str = "<arm>", *, tip: str | None = None,
               base: str | None = None, lock: Mapping[str, float | None] | None = None
               ) -> Arm:
    """The sub-chain of an arm written by hand (any kind), selected as in a URDF by link
    names (``tip``, ``base``; the arm's base link is "base") and joint names (``lock``:
    joint -> value, None for 0 or the middle of its range): the arm goes through its URDF
    (`arm_to_urdf`) and `chain_of`, so a locked joint's link is merged into the link before
    it (mass, com, parallel-axis theorem) exactly as for a URDF file, and the result is a
    ``kind = "frames"`` arm with the same gravity. Unnamed links and joints are ``link<i>``
    and ``joint<i>``. Errors name the link or joint that is missing (`derive.urdf_chain`)."""
    robot = read_robot(io.StringIO(arm_to_urdf(arm)))
    chain = chain_of(robot, source, tip=tip, base=base, lock=lock, what="arm")
    # arm_to_urdf turned the base so that gravity points along -z: give it back its size
    size = float(np.linalg.norm(arm.gravity if arm.kind != "planar"
                                else (*arm.gravity[:2], 0.0)))
    mapping = chain_to_mapping(chain, (0.0, 0.0, -size), "frames")
    given = {link.joint_name or f"joint{i + 1}": link for i, link in enumerate(arm.links)}
    for link in mapping["links"]:  # arm_to_urdf writes UNLIMITED where the arm gave no limit
        original = given.get(link["joint_name"])
        for key in ("effort", "velocity"):
            if original is not None and getattr(original, key) is None:
                link.pop(key, None)
    if arm.name is not None:
        mapping["name"] = arm.name
    return arm_from_mapping(mapping, source)


def load_any(path: str | Path, *, tip: str | None = None, base: str | None = None,
             lock: Mapping[str, float | None] | None = None) -> Arm:
    """An arm file by its suffix: ``.urdf`` through `load_urdf` (with the chain selection),
    anything else as TOML, with the selection of its [chain] table and of the arguments
    (which take precedence; the locks are merged) applied by `select_arm`."""
    path = Path(path)
    if path.suffix.lower() == ".urdf":
        return load_urdf(path, tip=tip, base=base, lock=lock)
    arm, chain = read_arm_file(path)
    tip = chain.get("tip") if tip is None else tip
    base = chain.get("base") if base is None else base
    locks = {**chain.get("lock", {}), **dict(lock or {})}
    if tip is None and base is None and not locks:
        return arm
    return select_arm(arm, str(path), tip=tip, base=base, lock=locks)


# --- export: a derive Arm as URDF -------------------------------------------------------------


def _dh_matrix(a: float, alpha: float, d: float, theta: float) -> np.ndarray:
    """A = Rot_z(theta) Trans_z(d) Trans_x(a) Rot_x(alpha) (standard DH)."""
    ct, st, ca_, sa = math.cos(theta), math.sin(theta), math.cos(alpha), math.sin(alpha)
    return np.array([[ct, -st * ca_, st * sa, a * ct], [st, ct * ca_, -ct * sa, a * st],
                     [0.0, sa, ca_, d], [0.0, 0.0, 0.0, 1.0]])


def _as_dh(link: DHLink | PlanarLink) -> DHLink:
    """A planar link as the DH link it is (a = length, frame i at the link's end); its
    in-plane inertia I_zz gets I_xx = I_yy = I_zz / 2, which planar motion never excites."""
    if isinstance(link, DHLink):
        return link
    along, across = link.com
    half = link.inertia / 2
    return DHLink("revolute", link.length, 0.0, 0.0, 0.0, link.mass,
                  (along - link.length, across, 0.0),
                  ((half, 0.0, 0.0), (0.0, half, 0.0), (0.0, 0.0, link.inertia)),
                  link.name, link.joint_name)


def _rotation_onto(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation taking unit a onto unit b (Rodrigues)."""
    v, c = np.cross(a, b), float(a @ b)
    if np.linalg.norm(v) < 1e-15:
        if c > 0:
            return np.eye(3)
        axis = perpendicular(a)  # half turn about any axis perpendicular to a
        return 2 * np.outer(axis, axis) - np.eye(3)
    k = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + k + k @ k / (1 + c)


def _pose(xyz: Sequence[float], rpy: Sequence[float]) -> np.ndarray:
    t = np.eye(4)
    t[:3, :3], t[:3, 3] = rpy_matrix(rpy), xyz
    return t


def _xyz_rpy(t: np.ndarray) -> str:
    xyz = " ".join(repr(float(v) + 0.0) for v in t[:3, 3])
    rpy = " ".join(repr(float(v) + 0.0) for v in matrix_rpy(t[:3, :3]))
    return f'<origin xyz="{xyz}" rpy="{rpy}"/>'


def arm_to_urdf(arm: Arm, limits: Sequence[tuple[float, float] | None] | None = None) -> str:
    """URDF text of a derive Arm (planar, DH or frames; ``limits`` default to the links'
    ``range``). Loading it with `load_urdf` (default
    gravity -9.81 z) gives the same dynamics: a fixed joint from a ``world`` link turns the
    arm's base so that its gravity points along -z.

    The URDF link i is DH frame i-1 turned by q_i (URDF applies the joint motion after the
    joint origin, DH before its fixed part), so joint i+1's origin is A_i(0) and link i's
    inertial origin places the com and the inertia axes of DH frame i."""
    g = np.asarray(arm.gravity, float)
    if arm.kind == "planar":
        g = np.array([g[0], g[1], 0.0])  # the z component has no effect on a planar arm
    base = np.eye(4)
    if np.linalg.norm(g) > 0:
        base[:3, :3] = _rotation_onto(g / np.linalg.norm(g), np.array([0.0, 0.0, -1.0]))
    name = arm.name or "arm"
    lines = ['<?xml version="1.0"?>', f'<robot name="{name}">', '  <link name="world"/>',
             '  <link name="base"/>',
             '  <joint name="world_to_base" type="fixed"><parent link="world"/>'
             f'<child link="base"/>{_xyz_rpy(base)}</joint>']
    previous, fixed_part = "base", np.eye(4)
    for i, raw in enumerate(arm.links):
        lname = raw.name or f"link{i + 1}"
        jname = raw.joint_name or f"joint{i + 1}"
        lim = limits[i] if limits is not None else raw.range
        if isinstance(raw, FrameLink):
            joint_origin, axis = _pose(raw.xyz, raw.rpy), raw.axis
            inertial = _pose(raw.com, (0.0, 0.0, 0.0))
            link, a_fixed = raw, None
        else:
            # Revolute: A_i = Rot_z(q) A_i(0); prismatic: Trans_z(d + q) = Trans_z(q)
            # Trans_z(d) commutes with Rot_z(theta), so A_i = Trans_z(q) A_i(0): motion first.
            link = _as_dh(raw)
            a_fixed = _dh_matrix(link.a, link.alpha, link.d, link.theta)
            inertial = a_fixed.copy()
            inertial[:3, 3] = a_fixed[:3, :3] @ np.asarray(link.com) + a_fixed[:3, 3]
            joint_origin, axis = fixed_part, (0.0, 0.0, 1.0)
        inertia = link.inertia
        effort = raw.effort if raw.effort is not None else UNLIMITED
        velocity = raw.velocity if raw.velocity is not None else UNLIMITED
        if lim is None and link.joint == "prismatic":
            lim = (-UNLIMITED, UNLIMITED)
        limit = "" if lim is None else (f'<limit lower="{lim[0]!r}" upper="{lim[1]!r}" '
                                        f'effort="{effort!r}" velocity="{velocity!r}"/>')
        jtype = "prismatic" if link.joint == "prismatic" else \
            ("revolute" if lim is not None else "continuous")
        axis_text = " ".join(repr(float(v)) for v in axis)
        lines += [
            f'  <link name="{lname}"><inertial>{_xyz_rpy(inertial)}<mass value="{link.mass!r}"/>'
            f'<inertia ixx="{inertia[0][0]!r}" ixy="{inertia[0][1]!r}" ixz="{inertia[0][2]!r}" '
            f'iyy="{inertia[1][1]!r}" iyz="{inertia[1][2]!r}" izz="{inertia[2][2]!r}"/>'
            "</inertial></link>",
            f'  <joint name="{jname}" type="{jtype}"><parent link="{previous}"/>'
            f'<child link="{lname}"/>{_xyz_rpy(joint_origin)}<axis xyz="{axis_text}"/>{limit}'
            "</joint>",
        ]
        previous, fixed_part = lname, a_fixed
    lines.append("</robot>")
    return "\n".join(lines) + "\n"
