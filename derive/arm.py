"""Arm description: plain dataclasses, the TOML file format, and their validation.

Two kinds of serial chain (see docs/arm-format.md):

* ``kind = "planar"``: revolute joints about z, every link in the x-y plane. Joint i's angle
  is measured from link i-1 (link 0 = the base x axis). Per link: ``length``, ``mass``,
  ``com = [along, across]`` (centre of mass along the link and across it, in the plane),
  ``inertia`` (scalar moment about the z axis through the centre of mass).
* ``kind = "dh"``: a general serial chain in standard Denavit-Hartenberg convention,
  ``A_i = Rot_z(theta_i) Trans_z(d_i) Trans_x(a_i) Rot_x(alpha_i)``; the joint variable adds
  to ``theta`` (revolute) or ``d`` (prismatic). Per link: ``mass``, ``com`` (3-vector in link
  frame i) and ``inertia`` (full 3x3 about the centre of mass, in link frame i).
* ``kind = "frames"``: a general serial chain in URDF form, link frame i follows from link
  frame i-1 by the joint's fixed origin and its motion,
  ``T_i = T_{i-1} Trans(xyz_i) Rot_rpy(rpy_i) M_i(q_i)`` with ``M_i = Rot(axis_i, q_i)``
  (revolute) or ``Trans(axis_i q_i)`` (prismatic). Exact for parallel and nearly parallel
  axes (no DH conversion). Per link: ``xyz``, ``rpy``, ``axis``, ``mass`` (>= 0: a massless
  link is fine when later links give its joint inertia), ``com`` and ``inertia`` in link
  frame i. What URDF loading (`derive.urdf`) produces.

Every kind takes optional joint limits per link: ``range = [lower, upper]`` (rad or m),
``effort`` (N m or N, > 0) and ``velocity`` (rad/s or m/s, > 0); they do not enter the
dynamics (nor the cache key), they bound the reference and are reported by the closed loop.

Validation is one routine over the plain mapping form (what ``tomllib`` returns), used both
for files and for dataclasses, so both give the same messages: each names the source, the
link and the field, and the bound broken. All problems are collected before raising.
"""

from __future__ import annotations

import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from .arm_schema import (  # noqa: F401  (re-exported: the format's constants)
    INERTIA_RTOL,
    JOINT_TYPES,
    KINDS,
    LIMIT_FIELDS,
    MIN_AXIS_NORM,
    check_mapping,
)
from .dh import matrix_rpy, rpy_matrix


class ArmError(ValueError):
    """Invalid arm description. ``problems`` holds one message per problem found."""

    def __init__(self, problems: list[str] | tuple[str, ...]):
        self.problems = tuple(problems)
        if len(self.problems) == 1:
            text = self.problems[0]
        else:
            text = f"{len(self.problems)} problems:\n" + "\n".join(
                f"  - {p}" for p in self.problems
            )
        super().__init__(text)


@dataclass(frozen=True)
class PlanarLink:
    """One link of a planar chain; its joint (at the link's start) is revolute about z."""

    length: float
    mass: float
    com: tuple[float, float]  # (along the link, across it), from the joint
    inertia: float  # about the z axis through the centre of mass
    name: str | None = None
    joint_name: str | None = None
    joint: str = "revolute"
    range: tuple[float, float] | None = None  # joint position limits (lower, upper)
    effort: float | None = None  # joint torque / force limit
    velocity: float | None = None  # joint speed limit


@dataclass(frozen=True)
class DHLink:
    """One link of a standard-DH chain; joint i moves frame i relative to frame i-1."""

    joint: str  # "revolute" (q adds to theta) or "prismatic" (q adds to d)
    a: float
    alpha: float
    d: float
    theta: float  # offset added to the joint variable when revolute
    mass: float
    com: tuple[float, float, float]  # in link frame i
    inertia: tuple[tuple[float, float, float], ...]  # 3x3 about the com, link frame i
    name: str | None = None
    joint_name: str | None = None
    range: tuple[float, float] | None = None  # joint position limits (lower, upper)
    effort: float | None = None  # joint torque / force limit
    velocity: float | None = None  # joint speed limit


@dataclass(frozen=True)
class FrameLink:
    """One link of a URDF-form chain: joint i's origin (``xyz``, ``rpy``: the pose of joint
    frame i at q = 0 in link frame i-1, link 0 the base), its ``axis`` (unit, joint frame)
    and link i's inertia; link frame i is joint frame i moved by q_i."""

    joint: str  # "revolute" (rotation about axis) or "prismatic" (translation along it)
    xyz: tuple[float, float, float]
    rpy: tuple[float, float, float]  # URDF roll-pitch-yaw: Rz(yaw) Ry(pitch) Rx(roll)
    axis: tuple[float, float, float]
    mass: float  # >= 0
    com: tuple[float, float, float]  # in link frame i
    inertia: tuple[tuple[float, float, float], ...]  # 3x3 about the com, link frame i axes
    name: str | None = None
    joint_name: str | None = None
    range: tuple[float, float] | None = None  # joint position limits (lower, upper)
    effort: float | None = None  # joint torque / force limit
    velocity: float | None = None  # joint speed limit


@dataclass(frozen=True)
class Arm:
    """A serial chain. ``gravity`` is the gravitational acceleration vector in the base frame
    (3 entries; for a planar arm its z entry has no effect). Validated on construction."""

    kind: str
    links: tuple[PlanarLink | DHLink | FrameLink, ...]
    gravity: tuple[float, float, float]
    name: str | None = None

    def __post_init__(self) -> None:
        data = arm_to_mapping(self)
        problems = check_mapping(data, "<Arm dataclass>")
        if problems:
            raise ArmError(problems)
        # Normalise to plain floats and tuples so equal arms hash equal (the cache key).
        clean = _build(data)
        object.__setattr__(self, "links", clean.links)
        object.__setattr__(self, "gravity", clean.gravity)

    @property
    def n(self) -> int:
        return len(self.links)

    @property
    def joint_types(self) -> tuple[str, ...]:
        return tuple(link.joint for link in self.links)


# ----------------------------------------------------------------------------------------
# ----------------------------------------------------------------------------------------
def _build(data: Mapping) -> Arm:
    """Dataclasses from an already validated mapping (plain floats and tuples)."""
    kind = data["kind"]
    links: list[PlanarLink | DHLink | FrameLink] = []
    for link in data["links"]:
        limits = _limits(link)
        if kind == "frames":
            axis = np.asarray(link["axis"], float)
            links.append(FrameLink(
                joint=link["joint"], xyz=_floats(link["xyz"]), rpy=_floats(link["rpy"]),
                axis=_floats(axis / np.linalg.norm(axis)), mass=float(link["mass"]),
                com=_floats(link["com"]),
                inertia=tuple(_floats(row) for row in link["inertia"]),
                name=link.get("name"), joint_name=link.get("joint_name"), **limits))
        elif kind == "planar":
            links.append(PlanarLink(
                length=float(link["length"]), mass=float(link["mass"]),
                com=tuple(float(x) for x in link["com"]), inertia=float(link["inertia"]),
                name=link.get("name"), joint_name=link.get("joint_name"),
                joint=link.get("joint", "revolute"), **limits))
        else:
            links.append(DHLink(
                joint=link["joint"], a=float(link["a"]), alpha=float(link["alpha"]),
                d=float(link["d"]), theta=float(link["theta"]), mass=float(link["mass"]),
                com=tuple(float(x) for x in link["com"]),
                inertia=tuple(tuple(float(x) for x in row) for row in link["inertia"]),
                name=link.get("name"), joint_name=link.get("joint_name"), **limits))
    arm = object.__new__(Arm)  # skip __post_init__: the mapping was validated already
    for key, value in (("kind", kind), ("links", tuple(links)),
                       ("gravity", tuple(float(x) for x in data["gravity"])),
                       ("name", data.get("name"))):
        object.__setattr__(arm, key, value)
    return arm


def _floats(values: Any) -> tuple[float, ...]:
    return tuple(float(x) + 0.0 for x in values)


def _limits(link: Mapping) -> dict[str, Any]:
    """The optional limit fields of a validated link mapping, as dataclass keywords."""
    out: dict[str, Any] = {}
    if "range" in link:
        out["range"] = _floats(link["range"])
    for key in ("effort", "velocity"):
        if key in link:
            out[key] = float(link[key])
    return out


def _link_to_mapping(link: Any) -> Any:
    if isinstance(link, PlanarLink):
        out = {"length": link.length, "mass": link.mass, "com": _plain(link.com),
               "inertia": link.inertia, "joint": link.joint}
    elif isinstance(link, DHLink):
        out = {"joint": link.joint, "a": link.a, "alpha": link.alpha, "d": link.d,
               "theta": link.theta, "mass": link.mass, "com": _plain(link.com),
               "inertia": _plain(link.inertia)}
    elif isinstance(link, FrameLink):
        out = {"joint": link.joint, "xyz": _plain(link.xyz), "rpy": _plain(link.rpy),
               "axis": _plain(link.axis), "mass": link.mass, "com": _plain(link.com),
               "inertia": _plain(link.inertia)}
    else:
        return link  # reported by the validator as "not a table"
    if link.range is not None:
        out["range"] = _plain(link.range)
    for key in ("name", "joint_name", "effort", "velocity"):
        if getattr(link, key) is not None:
            out[key] = getattr(link, key)
    return out


def _plain(x: Any) -> Any:
    """Nested sequences/arrays to lists of Python scalars (for checks and hashing)."""
    if isinstance(x, np.ndarray):
        x = x.tolist()
    if isinstance(x, list | tuple):
        return [_plain(v) for v in x]
    if isinstance(x, np.generic):
        return x.item()
    return x


def arm_to_mapping(arm: Arm) -> dict:
    """The mapping (TOML) form of an arm; inverse of the loader. Anything that is not a
    link dataclass is passed through for the validator to report."""
    links = arm.links
    if isinstance(links, list | tuple):
        links = [_link_to_mapping(link) for link in links]
    out = {"kind": arm.kind, "gravity": _plain(arm.gravity), "links": links}
    if arm.name is not None:
        out["name"] = arm.name
    return out


def arm_from_mapping(data: Any, source: str = "<mapping>") -> Arm:
    """Validate a mapping and build the Arm, or raise ArmError listing every problem."""
    problems = check_mapping(data, source)
    if problems:
        raise ArmError(problems)
    return _build(data)


def _read_toml(path: Path) -> dict:
    try:
        with open(path, "rb") as f:
            return tomllib.load(f)
    except FileNotFoundError:
        raise ArmError([f"{path}: file not found"]) from None
    except OSError as exc:
        raise ArmError([f"{path}: cannot read ({exc.strerror})"]) from None
    except tomllib.TOMLDecodeError as exc:
        raise ArmError([f"{path}: not valid TOML: {exc}"]) from None
    except UnicodeDecodeError:
        raise ArmError([f"{path}: not valid TOML: not UTF-8 text"]) from None


def check_file(path: str | Path) -> list[str]:
    """Every problem of an arm file (empty list if it is valid); for ``rmfc check``."""
    path = Path(path)
    try:
        data = _read_toml(path)
    except ArmError as exc:
        return list(exc.problems)
    return check_mapping(data, str(path))


def read_arm_file(path: str | Path) -> tuple[Arm, dict]:
    """(the arm of a TOML file, its [chain] selection table or {}): validated; the selection
    is applied by `derive.urdf.load_any`."""
    path = Path(path)
    data = _read_toml(path)
    arm = arm_from_mapping(data, str(path))
    return arm, dict(data.get("chain", {}))


def load_arm(path: str | Path) -> Arm:
    """Read and validate an arm TOML file; raises ArmError naming file, link and field. A
    file with a [chain] selection is refused here (it names a sub-chain this loader cannot
    cut): `derive.load_any` applies it."""
    arm, chain = read_arm_file(path)
    if chain:
        raise ArmError([f"{path}: has a [chain] selection (base, tip, lock): load it with "
                        "derive.load_any, which cuts the sub-chain"])
    return arm


# --- arms derived from arms: joint zeros moved, a point mass added --------------------------


def _rotation(axis: tuple[float, ...], angle: float) -> np.ndarray:
    """Rot(axis, angle) by Rodrigues' formula (axis a unit vector)."""
    k = np.asarray(axis, float)
    skew = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + np.sin(angle) * skew + (1.0 - np.cos(angle)) * skew @ skew


def shift_joint_zeros(arm: Arm, zeros: tuple[float, ...] | list[float]) -> Arm:
    """The same arm with joint i measured from ``zeros[i]``: q'_i = q_i - zeros[i], so the
    dynamics at q' equal the original's at q' + zeros, and each ``range`` moves by -zeros[i].

    Exact in every kind that has a joint offset: a URDF-form link's motion about a fixed
    axis composes, M(q' + c) = M(c) M(q'), so M(c) moves into the origin (``rpy`` of
    Rot_rpy(rpy) Rot(axis, c), or ``xyz`` + Rot_rpy(rpy) axis c for a prismatic joint); a DH
    link takes c into ``theta`` (revolute) or ``d`` (prismatic). A planar chain has no joint
    offset field: a non-zero zero there is refused. Used to centre the reference model of a
    joint whose range does not contain 0 (`rmfc_codegen.design.reference.reference_centres`)."""
    if len(zeros) != arm.n:
        raise ArmError([f"zeros: {len(zeros)} values for an arm of {arm.n} joints"])
    links = []
    for i, (link, c) in enumerate(zip(arm.links, zeros, strict=True)):
        c = float(c)
        if c == 0.0:
            links.append(link)
            continue
        if isinstance(link, PlanarLink):
            raise ArmError([f"link {i + 1}: a planar chain has no joint offset; its zero "
                            "cannot move (use kind = \"dh\" or \"frames\")"])
        changes: dict[str, Any] = {}
        if link.range is not None:
            changes["range"] = (link.range[0] - c, link.range[1] - c)
        if isinstance(link, DHLink):
            key = "theta" if link.joint == "revolute" else "d"
            changes[key] = getattr(link, key) + c
        elif link.joint == "revolute":
            changes["rpy"] = matrix_rpy(rpy_matrix(link.rpy) @ _rotation(link.axis, c))
        else:
            step = rpy_matrix(link.rpy) @ np.asarray(link.axis, float) * c
            changes["xyz"] = tuple(float(a + b) for a, b in zip(link.xyz, step, strict=True))
        links.append(replace(link, **changes))
    return Arm(kind=arm.kind, links=tuple(links), gravity=arm.gravity, name=arm.name)


def with_point_mass(arm: Arm, mass: float, point: tuple[float, ...] | list[float]) -> Arm:
    """The arm with a point mass ``mass`` (kg) rigidly fixed to its last link at ``point``
    (in that link's frame: 3 numbers, or 2 for a planar link, from its joint along and
    across it), e.g. a payload at the tool flange. Mass, centre of mass and inertia about
    the new centre of mass by the parallel-axis theorem: I' = I + m |r|^2 E - m r r^T
    summed over the link (r from its old com) and the point (r from the point)."""
    if not (isinstance(mass, int | float) and np.isfinite(mass) and mass >= 0):
        raise ArmError([f"payload mass must be a finite number >= 0 kg, got {mass!r}"])
    last = arm.links[-1]
    size = 2 if isinstance(last, PlanarLink) else 3
    p = np.asarray(point, float)
    if p.shape != (size,) or not np.all(np.isfinite(p)):
        raise ArmError([f"payload point must be {size} finite numbers, got {point!r}"])
    if mass == 0:
        return arm
    com = np.asarray(last.com, float)
    total = last.mass + mass
    new = (last.mass * com + mass * p) / total
    if isinstance(last, PlanarLink):
        inertia = (last.inertia + last.mass * float((com - new) @ (com - new))
                   + mass * float((p - new) @ (p - new)))
        changed = replace(last, mass=total, com=tuple(float(v) for v in new), inertia=inertia)
    else:
        def shift(r: np.ndarray) -> np.ndarray:  # a unit mass at r about the origin
            return float(r @ r) * np.eye(3) - np.outer(r, r)

        inertia = np.asarray(last.inertia, float) + last.mass * shift(com - new) + mass * shift(
            p - new)
        inertia = 0.5 * (inertia + inertia.T)
        changed = replace(last, mass=total, com=tuple(float(v) for v in new),
                          inertia=tuple(tuple(float(v) for v in row) for row in inertia))
    return Arm(kind=arm.kind, links=(*arm.links[:-1], changed), gravity=arm.gravity,
               name=arm.name)


ARMS_DIR = Path(__file__).resolve().parent / "arms"


def shipped_arms() -> list[str]:
    """Names of the arm files shipped with the package (``derive/arms/*.toml``)."""
    return sorted(p.stem for p in ARMS_DIR.glob("*.toml"))


def arm_path(spec: str | Path) -> Path:
    """The file an ARM argument names: a path as given, or a shipped arm's file by name
    (``paper_2link``, ``ur5_like``, ...) or by its file name (``paper_2link.toml``, as the
    exported packages' regenerate command writes it) when no such path exists."""
    path = Path(spec)
    if path.exists():
        return path
    name = path.stem if path.suffix == ".toml" and path.name == str(spec) else str(spec)
    if name in shipped_arms():
        return ARMS_DIR / f"{name}.toml"
    return path


def shipped_arm(name: str) -> Arm:
    """Load a shipped arm by name, e.g. ``shipped_arm("ur5_like")``."""
    path = ARMS_DIR / f"{name}.toml"
    if not path.is_file():
        raise ArmError([f"no shipped arm {name!r}; available: {', '.join(shipped_arms())}"])
    return load_arm(path)


def paper_arm(nominal: bool = False) -> Arm:
    """The paper's two-link arm (Table I; spec Section 5): real or nominal parameters."""
    return shipped_arm("paper_2link_nominal" if nominal else "paper_2link")
