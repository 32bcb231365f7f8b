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

Validation is one routine over the plain mapping form (what ``tomllib`` returns), used both
for files and for dataclasses, so both give the same messages: each names the source, the
link and the field, and the bound broken. All problems are collected before raising.
"""

from __future__ import annotations

import keyword
import math
import numbers
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

KINDS = ("planar", "dh")
JOINT_TYPES = ("revolute", "prismatic")

# Relative tolerance of the inertia checks: a matrix typed with ~12 significant digits, or
# rotated in double precision, must pass; a physically wrong one is off by far more.
INERTIA_RTOL = 1e-9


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


@dataclass(frozen=True)
class Arm:
    """A serial chain. ``gravity`` is the gravitational acceleration vector in the base frame
    (3 entries; for a planar arm its z entry has no effect). Validated on construction."""

    kind: str
    links: tuple[PlanarLink | DHLink, ...]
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
# Schema. A field spec is (type tag, required).
_TOP = {"kind": ("kind", True), "name": ("name", False), "gravity": ("gravity", True),
        "links": ("links", True)}
_PLANAR = {
    "length": ("number", True), "mass": ("number", True), "com": ("vec2", True),
    "inertia": ("number", True), "name": ("name", False), "joint_name": ("name", False),
    "joint": ("joint", False),
}
_DH = {
    "joint": ("joint", True), "a": ("number", True), "alpha": ("number", True),
    "d": ("number", True), "theta": ("number", True), "mass": ("number", True),
    "com": ("vec3", True), "inertia": ("mat3", True), "name": ("name", False),
    "joint_name": ("name", False),
}


def _is_number(x: Any) -> bool:
    return isinstance(x, numbers.Real) and not isinstance(x, bool)


def _fmt(x: Any) -> str:
    return repr(x) if not isinstance(x, float) else f"{x:.6g}"


def _check_value(tag: str, value: Any) -> str | None:
    """Type and finiteness of one value; returns what is wrong, or None."""
    if tag == "number":
        if not _is_number(value):
            return f"must be a number, got {type(value).__name__} {value!r}"
        if not math.isfinite(value):
            return f"must be finite, got {value!r}"
        return None
    if tag in ("vec2", "vec3", "gravity"):
        size = {"vec2": (2,), "vec3": (3,), "gravity": (3,)}[tag]
        if not isinstance(value, list | tuple) or len(value) not in size:
            return f"must be a list of {size[0]} numbers, got {value!r}"
        for x in value:
            if not _is_number(x):
                return f"must be a list of {size[0]} numbers, got {value!r}"
            if not math.isfinite(x):
                return f"entries must be finite, got {value!r}"
        return None
    if tag == "mat3":
        if not (isinstance(value, list | tuple) and len(value) == 3 and all(
                isinstance(r, list | tuple) and len(r) == 3 for r in value)):
            return f"must be a 3x3 list of lists of numbers, got {value!r}"
        for row in value:
            for x in row:
                if not _is_number(x):
                    return f"must be a 3x3 list of lists of numbers, got {value!r}"
                if not math.isfinite(x):
                    return f"entries must be finite, got {value!r}"
        return None
    if tag == "name":
        if not isinstance(value, str):
            return f"must be a string, got {value!r}"
        if not value.isidentifier() or keyword.iskeyword(value):
            return f"must be a valid identifier (letters, digits, _; not a keyword), got {value!r}"
        return None
    if tag == "joint":
        if value not in JOINT_TYPES:
            return f"unknown joint type {value!r}, expected one of {', '.join(JOINT_TYPES)}"
        return None
    if tag == "links":
        return None  # checked by check_mapping, which needs the kind first
    if tag == "kind":
        if value not in KINDS:
            return f"unknown arm kind {value!r}, expected one of {', '.join(KINDS)}"
        return None
    raise AssertionError(tag)  # pragma: no cover - schema tags are fixed above


def _check_inertia3(matrix: list) -> str | None:
    """Symmetry, positive semidefiniteness and the triangle inequality of the principal
    moments (I_a <= I_b + I_c for every permutation: a rigid body's mass lies somewhere)."""
    m = np.array(matrix, dtype=float)
    scale = float(np.max(np.abs(m)))
    tol = INERTIA_RTOL * max(scale, np.finfo(float).tiny)
    asym = float(np.max(np.abs(m - m.T)))
    if asym > tol:
        return f"must be symmetric, |I - I^T| = {asym:.3g} > {tol:.3g}"
    moments = np.linalg.eigvalsh(0.5 * (m + m.T))
    if moments[0] < -tol:
        return ("must be positive semidefinite, smallest principal moment "
                f"{moments[0]:.6g} < 0")
    if moments[2] > moments[0] + moments[1] + tol:
        return ("principal moments must satisfy the triangle inequality "
                f"I_max <= sum of the other two, got {moments[2]:.6g} > "
                f"{moments[0]:.6g} + {moments[1]:.6g}")
    return None


def _link_where(source: str, i: int, link: Any) -> str:
    name = link.get("name") if isinstance(link, Mapping) else None
    label = f" ({name!r})" if isinstance(name, str) else ""
    return f"{source}: link {i + 1}{label}"


def _check_fields(data: Mapping, schema: dict, where: str) -> list[str]:
    problems = []
    for key in data:
        if key not in schema:
            problems.append(f'{where}: unknown field "{key}" (allowed: {", ".join(schema)})')
    for key, (tag, required) in schema.items():
        if key not in data:
            if required:
                problems.append(f'{where}: missing field "{key}"')
            continue
        what = _check_value(tag, data[key])
        if what:
            problems.append(f'{where}: field "{key}" {what}')
    return problems


def check_mapping(data: Any, source: str) -> list[str]:
    """All problems of an arm in mapping form (as read from TOML); empty if valid."""
    if not isinstance(data, Mapping):
        return [f"{source}: an arm must be a table, got {type(data).__name__}"]
    problems = _check_fields(data, _TOP, source)
    if problems and ("kind" not in data or "links" not in data):
        return problems
    kind = data.get("kind")
    links = data.get("links")
    if not isinstance(links, list | tuple) or not all(isinstance(x, Mapping) for x in links):
        problems.append(f'{source}: field "links" must be an array of tables ([[links]])')
        return problems
    if len(links) == 0:
        problems.append(f'{source}: field "links" has zero links, need at least 1')
        return problems
    schema = _PLANAR if kind == "planar" else _DH if kind == "dh" else None
    if schema is None:
        return problems
    seen: dict[str, dict[str, int]] = {"name": {}, "joint_name": {}}
    for i, link in enumerate(links):
        where = _link_where(source, i, link)
        link_problems = _check_fields(link, schema, where)
        problems += link_problems
        bad = {p.split('"')[1] for p in link_problems if '"' in p}
        problems += _check_bounds(kind, link, bad, where)
        for key in seen:
            value = link.get(key)
            if isinstance(value, str) and key not in bad:
                if value in seen[key]:
                    problems.append(f'{where}: field "{key}" duplicate name {value!r} '
                                    f"(also link {seen[key][value] + 1})")
                else:
                    seen[key][value] = i
    return problems


def _check_bounds(kind: str, link: Mapping, bad: set[str], where: str) -> list[str]:
    """Physical bounds of the fields that passed the type checks."""
    problems = []

    def ok(key: str) -> bool:
        return key in link and key not in bad

    if ok("mass") and not link["mass"] > 0:
        problems.append(f'{where}: field "mass" must be > 0, got {_fmt(link["mass"])}')
    if kind == "planar":
        if ok("length") and link["length"] < 0:
            problems.append(f'{where}: field "length" must be >= 0, got {_fmt(link["length"])}')
        if ok("inertia") and link["inertia"] < 0:
            problems.append(f'{where}: field "inertia" must be >= 0 (positive semidefinite), '
                            f'got {_fmt(link["inertia"])}')
        if link.get("joint", "revolute") != "revolute" and "joint" not in bad:
            problems.append(f'{where}: field "joint" unknown joint type {link["joint"]!r} for a '
                            'planar chain, expected revolute (use kind = "dh" for prismatic)')
    elif ok("inertia"):
        what = _check_inertia3(link["inertia"])
        if what:
            problems.append(f'{where}: field "inertia" {what}')
    return problems


# ----------------------------------------------------------------------------------------
def _build(data: Mapping) -> Arm:
    """Dataclasses from an already validated mapping (plain floats and tuples)."""
    kind = data["kind"]
    links: list[PlanarLink | DHLink] = []
    for link in data["links"]:
        if kind == "planar":
            links.append(PlanarLink(
                length=float(link["length"]), mass=float(link["mass"]),
                com=tuple(float(x) for x in link["com"]), inertia=float(link["inertia"]),
                name=link.get("name"), joint_name=link.get("joint_name"),
                joint=link.get("joint", "revolute")))
        else:
            links.append(DHLink(
                joint=link["joint"], a=float(link["a"]), alpha=float(link["alpha"]),
                d=float(link["d"]), theta=float(link["theta"]), mass=float(link["mass"]),
                com=tuple(float(x) for x in link["com"]),
                inertia=tuple(tuple(float(x) for x in row) for row in link["inertia"]),
                name=link.get("name"), joint_name=link.get("joint_name")))
    arm = object.__new__(Arm)  # skip __post_init__: the mapping was validated already
    for key, value in (("kind", kind), ("links", tuple(links)),
                       ("gravity", tuple(float(x) for x in data["gravity"])),
                       ("name", data.get("name"))):
        object.__setattr__(arm, key, value)
    return arm


def _link_to_mapping(link: Any) -> Any:
    if isinstance(link, PlanarLink):
        out = {"length": link.length, "mass": link.mass, "com": _plain(link.com),
               "inertia": link.inertia, "joint": link.joint}
    elif isinstance(link, DHLink):
        out = {"joint": link.joint, "a": link.a, "alpha": link.alpha, "d": link.d,
               "theta": link.theta, "mass": link.mass, "com": _plain(link.com),
               "inertia": _plain(link.inertia)}
    else:
        return link  # reported by the validator as "not a table"
    for key in ("name", "joint_name"):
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


def load_arm(path: str | Path) -> Arm:
    """Read and validate an arm TOML file; raises ArmError naming file, link and field."""
    path = Path(path)
    return arm_from_mapping(_read_toml(path), str(path))


ARMS_DIR = Path(__file__).resolve().parent / "arms"


def shipped_arms() -> list[str]:
    """Names of the arm files shipped with the package (``derive/arms/*.toml``)."""
    return sorted(p.stem for p in ARMS_DIR.glob("*.toml"))


def arm_path(spec: str | Path) -> Path:
    """The file an ARM argument names: a path as given, or a shipped arm's file by name
    (``paper_2link``, ``ur5_like``, ...) when no such path exists."""
    path = Path(spec)
    if not path.exists() and str(spec) in shipped_arms():
        return ARMS_DIR / f"{spec}.toml"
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
