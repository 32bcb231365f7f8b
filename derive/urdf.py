"""URDF import (and export) of serial chains: `load_urdf(path) -> Arm`.

A URDF file is parsed by `yourdfpy` (a maintained, pure-Python URDF parser on PyPI; only its
XML model is used: no meshes, no scene graph). The kinematic tree must be one serial chain
of moving joints (``revolute``, ``continuous`` = revolute, ``prismatic``); ``fixed`` joints
are merged: every link rigidly attached to a moving body (by any tree of fixed joints) adds
its mass, centre of mass and inertia to that body (parallel-axis theorem), links fixed to the
root are the base and drop out. Refused, with a message naming the file, the joint or link
and the reason: ``floating`` / ``planar`` / unknown joint types, ``mimic`` joints, branched
trees (two moving chains below one link), closed chains (a link that is the child of two
joints), several roots, a moving body without mass, zero joint axes.

Why the chain is converted to standard Denavit-Hartenberg form, and how: `derive.dh`.
"""

from __future__ import annotations

import math
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .arm import Arm, ArmError, DHLink, PlanarLink, arm_from_mapping, load_arm
from .dh import GEOM_TOL, SNAP, clean, dh_frames, matrix_rpy, perpendicular, unit
from .dh import DHFrames as DHFrames  # re-exported
from .dh import rpy_matrix as rpy_matrix  # re-exported (URDF's rotation convention)

# Gravity of an imported URDF in its root frame: URDF has no gravity element and ROS's
# convention is z up, so the default is 9.81 m/s^2 along -z.
DEFAULT_GRAVITY = (0.0, 0.0, -9.81)
MOVING = {"revolute": "revolute", "continuous": "revolute", "prismatic": "prismatic"}


# --- plain data of a parsed chain -------------------------------------------------------------


@dataclass(frozen=True)
class ChainJoint:
    """One moving joint at q = 0, in the URDF root frame."""

    name: str
    joint: str  # "revolute" or "prismatic"
    point: tuple[float, float, float]  # a point of the joint axis (the joint frame origin)
    axis: tuple[float, float, float]  # unit axis direction (positive q turns/moves along it)
    limits: tuple[float, float] | None  # (lower, upper) from <limit>, None if absent/continuous


@dataclass(frozen=True)
class Body:
    """A rigid body moved by one joint: its links (merged across fixed joints) at q = 0."""

    name: str  # the child link of the moving joint
    links: tuple[str, ...]
    mass: float
    com: tuple[float, float, float]  # root frame
    inertia: tuple[tuple[float, float, float], ...]  # about the com, root-frame axes


@dataclass(frozen=True)
class UrdfChain:
    """A URDF serial chain: joints[i] moves bodies[i] (and everything after it)."""

    name: str
    joints: tuple[ChainJoint, ...]
    bodies: tuple[Body, ...]


@dataclass(frozen=True)
class UrdfImport:
    """What `read_urdf` returns: the Arm, the joint limits and the parsed chain."""

    arm: Arm
    limits: tuple[tuple[float, float] | None, ...]
    chain: UrdfChain


# --- parsing and topology ---------------------------------------------------------------------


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


def _parse(path: Path) -> Any:
    """The yourdfpy Robot of a file, or ArmError naming the file."""
    if not path.is_file():
        raise ArmError([f"{path}: file not found"])
    try:  # lazy: yourdfpy (with trimesh) takes ~0.8 s to import; only URDF reading needs it
        import yourdfpy
    except ImportError:  # pragma: no cover - a dependency of the package
        raise ArmError([f"{path}: reading URDF needs the package yourdfpy "
                        "(pip install yourdfpy)"]) from None
    # yourdfpy falls back to a recovering parser on broken XML; a truncated file must be an
    # error, so the XML is checked strictly first (lxml is yourdfpy's own XML library).
    from lxml import etree  # lazy: comes with yourdfpy, not a dependency of its own

    try:
        root = etree.parse(str(path)).getroot()
    except (etree.XMLSyntaxError, OSError) as exc:
        raise ArmError([f"{path}: not a readable URDF file: {exc}"]) from None
    if root.tag != "robot":
        raise ArmError([f"{path}: not a readable URDF file: the root element is <{root.tag}>, "
                        "expected <robot>"])
    try:
        urdf = yourdfpy.URDF.load(str(path), build_scene_graph=False, load_meshes=False,
                                  build_collision_scene_graph=False,
                                  load_collision_meshes=False)
    except Exception as exc:  # lxml / float parsing errors of a malformed file
        raise ArmError([f"{path}: not a readable URDF file: {type(exc).__name__}: {exc}"]) \
            from None
    return urdf.robot


def _origin(m: Any) -> np.ndarray:
    return np.eye(4) if m is None else np.asarray(m, float)


def _check_joints(robot: Any, src: str) -> list[str]:
    """Joint types, mimic tags and link references."""
    problems = []
    links = {link.name for link in robot.links}
    for j in robot.joints:
        where = f'{src}: joint "{j.name}"'
        if j.type not in MOVING and j.type != "fixed":
            problems.append(f"{where}: unsupported joint type {j.type!r} (supported: revolute, "
                            "continuous, prismatic, and fixed joints, which are merged)")
        if j.mimic is not None:
            problems.append(f"{where}: mimic joints are not supported (a mimic joint is not "
                            "an independent degree of freedom)")
        for role, name in (("parent", j.parent), ("child", j.child)):
            if name not in links:
                problems.append(f'{where}: {role} link "{name}" is not defined')
        if j.type in MOVING:
            axis = np.asarray(j.axis, float)
            if not np.all(np.isfinite(axis)) or np.linalg.norm(axis) < GEOM_TOL:
                problems.append(f"{where}: axis {axis.tolist()} must be a non-zero vector")
        if not np.all(np.isfinite(_origin(j.origin))):
            problems.append(f"{where}: origin must be finite")
    return problems


def _tree(robot: Any, src: str) -> tuple[str, dict[str, list[Any]]]:
    """(root link, children map link -> child joints); refuses closed chains and forests."""
    parent_of: dict[str, Any] = {}
    problems = []
    for j in robot.joints:
        if j.child in parent_of:
            problems.append(f'{src}: link "{j.child}" is the child of joints '
                            f'"{parent_of[j.child].name}" and "{j.name}": closed chains are '
                            "not supported (a URDF must be a tree)")
        parent_of[j.child] = j
    roots = [link.name for link in robot.links if link.name not in parent_of]
    if problems:
        raise ArmError(problems)
    if len(roots) != 1:
        what = "no root link (the joints form a loop)" if not roots else \
            f"{len(roots)} root links ({', '.join(roots)}): the links must form one tree"
        raise ArmError([f"{src}: {what}"])
    children: dict[str, list[Any]] = {link.name: [] for link in robot.links}
    for j in robot.joints:
        children[j.parent].append(j)
    # A loop not touching the root leaves links unreachable from it.
    seen, stack = set(), [roots[0]]
    while stack:
        link = stack.pop()
        seen.add(link)
        stack.extend(j.child for j in children[link])
    lost = sorted(set(children) - seen)
    if lost:
        raise ArmError([f"{src}: links {', '.join(lost)} are not connected to the root "
                        f'"{roots[0]}" (a loop of joints): closed chains are not supported'])
    return roots[0], children


def _has_moving(link: str, children: dict[str, list[Any]]) -> bool:
    stack = [link]
    while stack:
        here = stack.pop()
        for j in children[here]:
            if j.type in MOVING:
                return True
            stack.append(j.child)
    return False


def _inertial(link: Any, pose: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """(mass, com, inertia about the com) of one link in the root frame (zero if none)."""
    inertial = link.inertial
    if inertial is None or not inertial.mass:
        return 0.0, pose[:3, 3].copy(), np.zeros((3, 3))
    t = pose @ _origin(inertial.origin)
    inertia = np.zeros((3, 3)) if inertial.inertia is None else np.asarray(inertial.inertia, float)
    rot = t[:3, :3]
    return float(inertial.mass), t[:3, 3].copy(), rot @ inertia @ rot.T


def combine(parts: Sequence[tuple[float, np.ndarray, np.ndarray]]
            ) -> tuple[float, np.ndarray, np.ndarray]:
    """Mass, com and inertia about the com of rigidly joined parts (parallel-axis theorem)."""
    mass = sum(m for m, _, _ in parts)
    if mass <= 0:
        return 0.0, parts[0][1], np.zeros((3, 3))
    com = sum(m * c for m, c, _ in parts) / mass
    inertia = np.zeros((3, 3))
    for m, c, i in parts:
        r = c - com
        inertia += i + m * ((r @ r) * np.eye(3) - np.outer(r, r))
    return mass, com, 0.5 * (inertia + inertia.T)


def chain_of(robot: Any, source: str) -> UrdfChain:
    """The serial chain of moving joints of a parsed URDF robot, bodies merged across fixed
    joints, at q = 0 in the root frame; ArmError for what is not a serial chain."""
    problems = _check_joints(robot, source)
    if problems:
        raise ArmError(problems)
    root, children = _tree(robot, source)
    link_by_name = {link.name: link for link in robot.links}
    joints: list[ChainJoint] = []
    members: list[list[str]] = [[]]  # members[0]: the base (dropped); members[i]: body i
    parts: list[list[tuple]] = [[]]
    # Walk the tree from the root: a fixed joint keeps the current body, a moving joint
    # starts the next one. The branch check keeps that walk a single path of moving joints.
    stack: list[tuple[str, np.ndarray, int]] = [(root, np.eye(4), 0)]
    while stack:
        link, pose, body = stack.pop()
        members[body].append(link)
        parts[body].append(_inertial(link_by_name[link], pose))
        moving_kids = [j for j in children[link]
                       if j.type in MOVING or _has_moving(j.child, children)]
        if len(moving_kids) > 1:
            names = ", ".join(f'"{j.name}"' for j in moving_kids)
            raise ArmError([f'{source}: link "{link}" branches into joints {names} that each '
                            "lead to moving joints: only serial chains are supported"])
        for j in children[link]:
            child_pose = pose @ _origin(j.origin)
            if j.type in MOVING:
                axis = unit(child_pose[:3, :3] @ np.asarray(j.axis, float))
                lim = j.limit
                limits = None
                if j.type != "continuous" and lim is not None and lim.lower is not None \
                        and lim.upper is not None:
                    limits = (float(lim.lower), float(lim.upper))
                joints.append(ChainJoint(j.name, MOVING[j.type],
                                         tuple(float(v) for v in child_pose[:3, 3]),
                                         tuple(float(v) for v in axis), limits))
                members.append([])
                parts.append([])
                stack.append((j.child, child_pose, len(joints)))
            else:
                stack.append((j.child, child_pose, body))
    if not joints:
        raise ArmError([f"{source}: no revolute, continuous or prismatic joint: nothing moves"])
    bodies = []
    for i, joint in enumerate(joints, start=1):
        mass, com, inertia = combine(parts[i])
        if mass <= 0:
            raise ArmError([f'{source}: joint "{joint.name}" moves links '
                            f"{', '.join(members[i])} with no mass (no <inertial> with mass "
                            "> 0): the dynamics need a positive mass on every moving body"])
        bodies.append(Body(members[i][0], tuple(members[i]), mass,
                           tuple(float(v) for v in com),
                           tuple(tuple(float(v) for v in row) for row in inertia)))
    return UrdfChain(str(robot.name), tuple(joints), tuple(bodies))


def chain_to_mapping(chain: UrdfChain, gravity: Sequence[float] = DEFAULT_GRAVITY) -> dict:
    """The derive arm mapping (kind "dh") of a chain; gravity given in the URDF root frame."""
    frames = dh_frames([j.point for j in chain.joints], [j.axis for j in chain.joints])
    taken_links: set[str] = set()
    taken_joints: set[str] = set()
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
            "name": _identifier(body.name, taken_links),
            "joint_name": _identifier(joint.name, taken_joints),
        })
    g0 = clean(frames.rotations[0].T @ np.asarray(gravity, float))
    out = {"kind": "dh", "gravity": [float(v) for v in g0], "links": links}
    name = re.sub(r"\W", "_", chain.name)
    if name and name.isidentifier():
        out["name"] = name
    return out


def read_urdf(path: str | Path, gravity: Sequence[float] = DEFAULT_GRAVITY) -> UrdfImport:
    """Parse a URDF serial chain: the Arm (standard DH), joint limits and the parsed chain.

    ``gravity``: the gravitational acceleration in the URDF root frame (default -9.81 z).
    Raises ArmError naming the file and the joint or link at fault."""
    path = Path(path)
    g = np.asarray(gravity, float)
    if g.shape != (3,) or not np.all(np.isfinite(g)):
        raise ArmError([f"gravity must be 3 finite numbers, got {gravity!r}"])
    chain = chain_of(_parse(path), str(path))
    arm = arm_from_mapping(chain_to_mapping(chain, g), str(path))
    return UrdfImport(arm, tuple(j.limits for j in chain.joints), chain)


def load_urdf(path: str | Path, gravity: Sequence[float] = DEFAULT_GRAVITY) -> Arm:
    """Read a URDF serial chain as a derive Arm (see the module docstring)."""
    return read_urdf(path, gravity).arm


def load_any(path: str | Path) -> Arm:
    """An arm file by its suffix: ``.urdf`` through `load_urdf`, anything else as TOML."""
    path = Path(path)
    return load_urdf(path) if path.suffix.lower() == ".urdf" else load_arm(path)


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


def _xyz_rpy(t: np.ndarray) -> str:
    xyz = " ".join(repr(float(v) + 0.0) for v in t[:3, 3])
    rpy = " ".join(repr(float(v) + 0.0) for v in matrix_rpy(t[:3, :3]))
    return f'<origin xyz="{xyz}" rpy="{rpy}"/>'


def arm_to_urdf(arm: Arm, limits: Sequence[tuple[float, float] | None] | None = None) -> str:
    """URDF text of a derive Arm (planar or DH). Loading it with `load_urdf` (default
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
        link = _as_dh(raw)
        lname = link.name or f"link{i + 1}"
        jname = link.joint_name or f"joint{i + 1}"
        # Revolute: A_i = Rot_z(q) A_i(0); prismatic: Trans_z(d + q) = Trans_z(q) Trans_z(d)
        # commutes with Rot_z(theta), so A_i = Trans_z(q) A_i(0). Either way: motion first.
        a_fixed = _dh_matrix(link.a, link.alpha, link.d, link.theta)
        inertial = a_fixed.copy()
        inertial[:3, 3] = a_fixed[:3, :3] @ np.asarray(link.com) + a_fixed[:3, 3]
        inertia = link.inertia
        limit = ""
        lim = limits[i] if limits is not None else None
        if lim is not None:
            limit = f'<limit lower="{lim[0]!r}" upper="{lim[1]!r}" effort="1e6" velocity="1e6"/>'
        elif link.joint == "prismatic":
            limit = '<limit lower="-1e6" upper="1e6" effort="1e6" velocity="1e6"/>'
        jtype = "prismatic" if link.joint == "prismatic" else \
            ("revolute" if lim is not None else "continuous")
        lines += [
            f'  <link name="{lname}"><inertial>{_xyz_rpy(inertial)}<mass value="{link.mass!r}"/>'
            f'<inertia ixx="{inertia[0][0]!r}" ixy="{inertia[0][1]!r}" ixz="{inertia[0][2]!r}" '
            f'iyy="{inertia[1][1]!r}" iyz="{inertia[1][2]!r}" izz="{inertia[2][2]!r}"/>'
            "</inertial></link>",
            f'  <joint name="{jname}" type="{jtype}"><parent link="{previous}"/>'
            f'<child link="{lname}"/>{_xyz_rpy(fixed_part)}<axis xyz="0 0 1"/>{limit}</joint>',
        ]
        previous, fixed_part = lname, a_fixed
    lines.append("</robot>")
    return "\n".join(lines) + "\n"
