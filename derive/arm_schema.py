"""The arm file format's schema and its validation (docs/arm-format.md): field specs of each
arm kind, and `check_mapping`, which reports every problem of a plain mapping (what
``tomllib`` returns, or `derive.arm.arm_to_mapping` of the dataclasses) at once, each naming
the source, the link, the field and the bound broken. Used by `derive.arm` for files and for
dataclasses alike, so both give the same messages."""

from __future__ import annotations

import keyword
import math
import numbers
from collections.abc import Mapping
from typing import Any

import numpy as np

KINDS = ("planar", "dh", "frames")
JOINT_TYPES = ("revolute", "prismatic")

# Relative tolerance of the inertia checks: a matrix typed with ~12 significant digits, or
# rotated in double precision, must pass; a physically wrong one is off by far more.
INERTIA_RTOL = 1e-9


# Schema. A field spec is (type tag, required).
_TOP = {"kind": ("kind", True), "name": ("name", False), "gravity": ("gravity", True),
        "links": ("links", True), "chain": ("chain", False)}
# The optional [chain] table: the selection of a sub-chain (`derive.urdf.select_arm`).
CHAIN_FIELDS = ("base", "tip", "lock")
_LIMITS = {"range": ("range", False), "effort": ("positive", False),
           "velocity": ("positive", False)}
LIMIT_FIELDS = tuple(_LIMITS)
_PLANAR = {
    "length": ("number", True), "mass": ("number", True), "com": ("vec2", True),
    "inertia": ("number", True), "name": ("name", False), "joint_name": ("name", False),
    "joint": ("joint", False), **_LIMITS,
}
_DH = {
    "joint": ("joint", True), "a": ("number", True), "alpha": ("number", True),
    "d": ("number", True), "theta": ("number", True), "mass": ("number", True),
    "com": ("vec3", True), "inertia": ("mat3", True), "name": ("name", False),
    "joint_name": ("name", False), **_LIMITS,
}
_FRAMES = {
    "joint": ("joint", True), "xyz": ("vec3", True), "rpy": ("vec3", True),
    "axis": ("vec3", True), "mass": ("number", True), "com": ("vec3", True),
    "inertia": ("mat3", True), "name": ("name", False), "joint_name": ("name", False),
    **_LIMITS,
}
# A joint axis shorter than this is no direction (URDF axes are unit vectors).
MIN_AXIS_NORM = 1e-9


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
    if tag == "positive":
        what = _check_value("number", value)
        return what or (None if value > 0 else f"must be > 0, got {_fmt(value)}")
    if tag == "range":
        what = _check_value("vec2", value)
        if what or value[0] < value[1]:
            return what
        return f"must be [lower, upper] with lower < upper, got {value!r}"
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
    if tag == "chain":
        return _check_chain(value)
    if tag == "kind":
        if value not in KINDS:
            return f"unknown arm kind {value!r}, expected one of {', '.join(KINDS)}"
        return None
    raise AssertionError(tag)  # pragma: no cover - schema tags are fixed above


def _check_chain(value: Any) -> str | None:
    """The [chain] table: base and tip link names, lock = {joint name = value}."""
    if not isinstance(value, Mapping):
        return f"must be a table ([chain]), got {value!r}"
    for key in value:
        if key not in CHAIN_FIELDS:
            return f'unknown field "{key}" (allowed: {", ".join(CHAIN_FIELDS)})'
    for key in ("base", "tip"):
        if key in value and not isinstance(value[key], str):
            return f'"{key}" must be a link name (a string), got {value[key]!r}'
    lock = value.get("lock", {})
    if not isinstance(lock, Mapping):
        return f'"lock" must be a table {{joint name = value}}, got {lock!r}'
    for joint, v in lock.items():
        if not _is_number(v) or not math.isfinite(v):
            return f'"lock" joint "{joint}" must be a finite number (rad or m), got {v!r}'
    return None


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
    schema = {"planar": _PLANAR, "dh": _DH, "frames": _FRAMES}.get(kind)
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

    if kind == "frames":  # a massless link is fine when later links give its joint inertia
        if ok("mass") and link["mass"] < 0:
            problems.append(f'{where}: field "mass" must be >= 0, got {_fmt(link["mass"])}')
        if ok("axis") and math.hypot(*link["axis"]) < MIN_AXIS_NORM:
            problems.append(f'{where}: field "axis" must be a non-zero vector, got '
                            f'{link["axis"]!r}')
    elif ok("mass") and not link["mass"] > 0:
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
