"""The URDF elements a serial chain's dynamics needs, read with the standard library's
`xml.etree.ElementTree`: `<robot name>`, `<link name>` with `<inertial>` (`<origin xyz rpy>`,
`<mass value>`, `<inertia ixx ixy ixz iyy iyz izz>`), `<joint name type>` with `<parent
link>`, `<child link>`, `<origin>`, `<axis xyz>`, `<limit lower upper effort velocity>` and
`<mimic>`.
Visual, collision, mesh, material and transmission elements are not read, so reading a URDF
needs no mesh library. `read_robot(path) -> Robot`; a file that is not well-formed XML, has
another root element or a number that does not parse is an ArmError naming the file.

Defaults follow the URDF specification: no `<origin>` is the identity, no `<axis>` is
(1, 0, 0), no `<inertia>` is zero, a `<limit>` without lower or upper leaves it None.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .arm import ArmError
from .dh import rpy_matrix


@dataclass(frozen=True)
class Inertial:
    """A link's <inertial>: mass, 4x4 pose of the centre-of-mass frame, 3x3 inertia."""

    mass: float
    origin: np.ndarray
    inertia: np.ndarray


@dataclass(frozen=True)
class Link:
    """A <link>: its name and <inertial> (None if absent)."""

    name: str
    inertial: Inertial | None


@dataclass(frozen=True)
class Limit:
    """A joint's <limit>: lower, upper, effort, velocity (None where an attribute is absent)."""

    lower: float | None
    upper: float | None
    effort: float | None = None
    velocity: float | None = None


@dataclass(frozen=True)
class Joint:
    """A <joint>: type, parent and child link, 4x4 origin, axis, limit and mimic."""

    name: str
    type: str
    parent: str
    child: str
    origin: np.ndarray
    axis: np.ndarray
    limit: Limit | None
    mimic: str | None  # the joint it mimics, or None


@dataclass(frozen=True)
class Robot:
    """A <robot>: name, links and joints in file order."""

    name: str
    links: tuple[Link, ...]
    joints: tuple[Joint, ...]


def _numbers(text: str | None, count: int, default: tuple[float, ...], what: str) -> np.ndarray:
    if text is None:
        return np.array(default, dtype=float)
    parts = text.split()
    if len(parts) != count:
        raise ValueError(f"{what} = {text!r}: expected {count} numbers")
    return np.array([float(p) for p in parts], dtype=float)


def _number(element: ET.Element, key: str, what: str, default: float | None = None
            ) -> float | None:
    text = element.get(key)
    if text is None:
        return default
    try:
        return float(text)
    except ValueError:
        raise ValueError(f"{what} {key} = {text!r} is not a number") from None


def _origin(element: ET.Element | None, what: str) -> np.ndarray:
    t = np.eye(4)
    if element is not None:
        t[:3, 3] = _numbers(element.get("xyz"), 3, (0.0, 0.0, 0.0), f"{what} origin xyz")
        t[:3, :3] = rpy_matrix(_numbers(element.get("rpy"), 3, (0.0, 0.0, 0.0),
                                        f"{what} origin rpy"))
    return t


def _inertial(element: ET.Element | None, where: str) -> Inertial | None:
    if element is None:
        return None
    mass = element.find("mass")
    value = 0.0 if mass is None else _number(mass, "value", f"{where} mass", 0.0)
    inertia = np.zeros((3, 3))
    tensor = element.find("inertia")
    if tensor is not None:
        get = {k: _number(tensor, k, f"{where} inertia", 0.0)
               for k in ("ixx", "ixy", "ixz", "iyy", "iyz", "izz")}
        inertia = np.array([[get["ixx"], get["ixy"], get["ixz"]],
                            [get["ixy"], get["iyy"], get["iyz"]],
                            [get["ixz"], get["iyz"], get["izz"]]])
    return Inertial(float(value), _origin(element.find("origin"), where), inertia)


def _link_name(element: ET.Element | None) -> str:
    return "" if element is None else element.get("link", "")


def _joint(element: ET.Element) -> Joint:
    name = element.get("name", "")
    where = f'joint "{name}"'
    axis = element.find("axis")
    limit = element.find("limit")
    mimic = element.find("mimic")
    return Joint(
        name=name, type=element.get("type", ""),
        parent=_link_name(element.find("parent")), child=_link_name(element.find("child")),
        origin=_origin(element.find("origin"), where),
        axis=_numbers(None if axis is None else axis.get("xyz"), 3, (1.0, 0.0, 0.0),
                      f"{where} axis"),
        limit=None if limit is None else Limit(
            *(_number(limit, key, f"{where} limit")
              for key in ("lower", "upper", "effort", "velocity"))),
        mimic=None if mimic is None else mimic.get("joint", ""),
    )


def read_robot(path: Path) -> Robot:
    """The chain elements of a URDF file (module docstring)."""
    try:
        root = ET.parse(path).getroot()
    except (ET.ParseError, OSError) as exc:
        raise ArmError([f"{path}: not a readable URDF file: {exc}"]) from None
    if root.tag != "robot":
        raise ArmError([f"{path}: not a readable URDF file: the root element is <{root.tag}>, "
                        "expected <robot>"])
    try:
        links = tuple(Link(e.get("name", ""), _inertial(e.find("inertial"),
                                                        f'link "{e.get("name", "")}"'))
                      for e in root.findall("link"))
        joints = tuple(_joint(e) for e in root.findall("joint"))
    except ValueError as exc:
        raise ArmError([f"{path}: not a readable URDF file: {exc}"]) from None
    return Robot(root.get("name", ""), links, joints)
