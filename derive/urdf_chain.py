"""The serial chain a URDF tree is used as: topology checks, the selection of the chain
(``tip``, ``base``, ``lock``) and the merging of everything else into its bodies.

Selection. The degrees of freedom are the moving joints (``revolute``, ``continuous`` =
revolute, ``prismatic``) on the tree path from ``base`` (default: the root link) to ``tip``
(default: the end of the one path of free joints; refused with the branching link named
when free joints branch). Every other joint is fixed at a value: joints off that path,
joints between the root and ``base``, ``<mimic>`` joints and the joints named in ``lock``
(``{joint: value}``, value None for the default). The default value is 0 when 0 is inside
the joint's range, else the middle of the range (`lock_default`), as Pinocchio's reduced
models take a reference configuration. A ``<mimic>`` tag on a fixed joint has no effect.

Merging (spatial-inertia composition): every link's inertial is expressed in the frame of
the body it is rigidly attached to (through fixed and locked joints) and the parts are
summed (`combine`: total mass, com = mass-weighted mean, inertia about the com by the
parallel-axis theorem I = sum_k R_k I_k R_k^T + m_k (|r_k|^2 E - r_k r_k^T)). Links fixed
to the root (body 0) are the base and drop out. A body without mass is kept (its joint may
get inertia from later bodies; the mass matrix stays positive definite then).

Each chain joint keeps its URDF form: the origin relative to the previous body's frame and
its axis in the joint frame (`derive.arm.FrameLink`); the root-frame quantities at q = 0 are
kept too, for the DH conversion (`derive.dh`) of arms that want DH.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from .arm import MIN_AXIS_NORM, ArmError
from .urdf_xml import Joint, Robot

MOVING = {"revolute": "revolute", "continuous": "revolute", "prismatic": "prismatic"}


@dataclass(frozen=True)
class ChainJoint:
    """One degree of freedom at q = 0: root-frame point and axis (for DH), and its URDF form:
    ``origin`` (4x4, in the previous body's frame), ``local_axis`` (unit, joint frame)."""

    name: str
    joint: str  # "revolute" or "prismatic"
    point: tuple[float, float, float]  # a point of the joint axis (the joint frame origin)
    axis: tuple[float, float, float]  # unit axis direction (positive q turns/moves along it)
    limits: tuple[float, float] | None  # (lower, upper) from <limit>, None if absent/continuous
    origin: np.ndarray | None = None
    local_axis: tuple[float, float, float] | None = None
    effort: float | None = None
    velocity: float | None = None


@dataclass(frozen=True)
class Body:
    """A rigid body moved by one joint: its links (merged across fixed and locked joints):
    mass, com and inertia about the com in root-frame axes at q = 0, and in its own frame."""

    name: str  # the child link of the moving joint
    links: tuple[str, ...]
    mass: float
    com: tuple[float, float, float]  # root frame
    inertia: tuple[tuple[float, float, float], ...]  # about the com, root-frame axes
    frame_com: tuple[float, float, float] | None = None  # body (joint child) frame
    frame_inertia: tuple[tuple[float, float, float], ...] | None = None


@dataclass(frozen=True)
class UrdfChain:
    """A URDF serial chain: joints[i] moves bodies[i] (and everything after it); ``locked``
    maps every fixed-at-a-value moving joint to its value."""

    name: str
    joints: tuple[ChainJoint, ...]
    bodies: tuple[Body, ...]
    locked: tuple[tuple[str, float], ...] = ()
    tip: str | None = None  # the selection's tip link (the flange, for a payload there)
    tip_pose: np.ndarray | None = None  # 4x4 pose of the tip link in the last body's frame


# --- checks and topology ------------------------------------------------------------------


def check_joints(robot: Robot, src: str) -> list[str]:
    """Names, joint types and link references, and non-zero, finite axes."""
    if not robot.links:
        return [f"{src}: no <link> element: a URDF needs at least one link (an empty <robot>?)"]
    problems = [f"{src}: link {k + 1} has no name attribute"
                for k, link in enumerate(robot.links) if not link.name]
    links = {link.name for link in robot.links}
    for k, j in enumerate(robot.joints):
        where = f'{src}: joint "{j.name}"' if j.name else f"{src}: joint {k + 1} (no name)"
        if not j.name:
            problems.append(f"{where}: has no name attribute")
        if j.type not in MOVING and j.type != "fixed":
            problems.append(f"{where}: unsupported joint type {j.type!r} (supported: revolute, "
                            "continuous, prismatic, and fixed joints, which are merged)")
        for role, name in (("parent", j.parent), ("child", j.child)):
            if name not in links:
                problems.append(f'{where}: {role} link "{name}" is not defined')
        if j.type in MOVING:
            axis = np.asarray(j.axis, float)
            if not np.all(np.isfinite(axis)) or np.linalg.norm(axis) < MIN_AXIS_NORM:
                problems.append(f"{where}: axis {axis.tolist()} must be a non-zero vector")
        if not np.all(np.isfinite(j.origin)):
            problems.append(f"{where}: origin must be finite")
    return problems


def tree(robot: Robot, src: str) -> tuple[str, dict[str, list[Joint]], dict[str, Joint]]:
    """(root link, link -> child joints, link -> parent joint); refuses closed chains and
    forests."""
    parent_of: dict[str, Joint] = {}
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
    children: dict[str, list[Joint]] = {link.name: [] for link in robot.links}
    for j in robot.joints:
        children[j.parent].append(j)
    seen, stack = set(), [roots[0]]
    while stack:  # a loop not touching the root leaves links unreachable from it
        link = stack.pop()
        seen.add(link)
        stack.extend(j.child for j in children[link])
    lost = sorted(set(children) - seen)
    if lost:
        raise ArmError([f"{src}: links {', '.join(lost)} are not connected to the root "
                        f'"{roots[0]}" (a loop of joints): closed chains are not supported'])
    return roots[0], children, parent_of


def lock_default(joint: Joint) -> float:
    """The value a locked or off-chain joint is fixed at: 0 if inside its range (or it has
    none), else the middle of the range."""
    lim = joint.limit
    if joint.type == "continuous" or lim is None or lim.lower is None or lim.upper is None:
        return 0.0
    if lim.lower <= 0.0 <= lim.upper:
        return 0.0
    return 0.5 * (lim.lower + lim.upper)


def motion(joint: Joint, value: float) -> np.ndarray:
    """4x4 motion of a joint at ``value``: Rot(axis, value) (Rodrigues) or Trans(axis value)."""
    t = np.eye(4)
    if joint.type == "fixed" or value == 0.0:
        return t
    k = np.asarray(joint.axis, float) / np.linalg.norm(joint.axis)
    if MOVING[joint.type] == "prismatic":
        t[:3, 3] = k * value
        return t
    skew = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    t[:3, :3] = np.eye(3) + math.sin(value) * skew + (1 - math.cos(value)) * skew @ skew
    return t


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


# --- selection ------------------------------------------------------------------------------


def _path_to(link: str, parent_of: dict[str, Joint]) -> list[Joint]:
    """The joints from the root down to ``link``."""
    out = []
    while link in parent_of:
        out.append(parent_of[link])
        link = parent_of[link].parent
    return out[::-1]


def _default_tip(root: str, children: dict[str, list[Joint]], free: set[str],
                 src: str) -> str:
    """The end of the one path from the root that holds every free joint."""

    def has_free(link: str) -> bool:
        stack = [link]
        while stack:
            for j in children[stack.pop()]:
                if j.name in free:
                    return True
                stack.append(j.child)
        return False

    link = root
    while True:
        kids = [j for j in children[link] if j.name in free or has_free(j.child)]
        if not kids:
            return link
        if len(kids) > 1:
            names = ", ".join(f'"{j.name}"' for j in kids)
            raise ArmError([f'{src}: link "{link}" branches into joints {names} that each '
                            "lead to moving joints: only serial chains are supported; choose "
                            "one with tip=LINK (--tip LINK) or lock the others (--lock JOINT)"])
        link = kids[0].child


def select(robot: Robot, src: str, tip: str | None, base: str | None,
           lock: Mapping[str, float | None], what: str = "URDF"
           ) -> tuple[str, list[Joint], dict[str, float], str]:
    """(root, the chain's joints in order, every other moving joint -> its fixed value, the
    tip link); ``what`` names the description in messages ("URDF", "arm")."""
    problems = check_joints(robot, src)
    if problems:
        raise ArmError(problems)
    root, children, parent_of = tree(robot, src)
    joints = {j.name: j for j in robot.joints}
    for role, link in (("tip", tip), ("base", base)):
        if link is not None and link not in children:
            raise ArmError([f'{src}: {role} link "{link}" is not a link of the {what}'])
    unknown = [name for name in lock if name not in joints]
    if unknown:
        raise ArmError([f'{src}: locked joint "{name}" is not a joint of the {what}'
                        for name in unknown])
    fixed_lock = [name for name in lock if joints[name].type not in MOVING]
    if fixed_lock:
        raise ArmError([f'{src}: locked joint "{name}" is a fixed joint: nothing to lock'
                        for name in fixed_lock])
    free = {j.name for j in robot.joints
            if j.type in MOVING and j.mimic is None and j.name not in lock}
    if tip is None:
        tip = _default_tip(root if base is None else base, children, free, src)
    path = _path_to(tip, parent_of)
    if base is not None:
        above = _path_to(base, parent_of)
        if path[:len(above)] != above:
            raise ArmError([f'{src}: base link "{base}" is not on the path from the root '
                            f'"{root}" to the tip link "{tip}": the selection is not a chain'])
        path = path[len(above):]
    chain = [j for j in path if j.name in free]
    if not chain:
        raise ArmError([f"{src}: no revolute, continuous or prismatic joint: nothing moves"
                        + (f' between "{base or root}" and "{tip}"' if tip != root else "")])
    on_chain = {j.name for j in chain}
    values = {}
    for j in robot.joints:
        if j.type in MOVING and j.name not in on_chain:
            given = lock.get(j.name)
            values[j.name] = lock_default(j) if given is None else float(given)
    return root, chain, values, tip
