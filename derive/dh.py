"""Standard Denavit-Hartenberg description of a serial chain's joint axes (`dh_frames`),
and the small geometry it needs (URDF roll-pitch-yaw, unit vectors, snapping of rounding).

Why the chain is converted to standard Denavit-Hartenberg form: the derive stage derives DH
chains, and every serial chain of 1-DOF joints has an exact DH description (Spong,
Hutchinson, Vidyasagar, "Robot Modeling and Control", Sec. 3.3) once the base frame is
chosen with z_0 along the first joint axis. The base frame's pose does not enter the
dynamics except through gravity, which is rotated into it. So the conversion is exact: DH
frame i is rigidly attached to the same body as the URDF child link of joint i, and each
body's com and inertia are re-expressed in that frame.

Conversion (all at q = 0, in the URDF root frame): joint i's axis line (point p_i, unit u_i)
is z_{i-1}; frame i's x axis is the common normal from z_{i-1} to z_i and its origin is
where that normal meets z_i (parallel axes: the normal through o_{i-1}; coincident or
intersecting axes: the standard special cases); the last frame is z_{n-1} turned by q_n.
Then a_i, d_i, alpha_i, theta_i follow from o_i - o_{i-1} and the axes.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

# Tolerance of the geometric tests (parallel / intersecting axes), in metres and radians.
# URDF numbers carry ~6-17 significant digits; 1e-9 is far below any physical feature.
GEOM_TOL = 1e-9
# Entries below this (m or rad) are rounding of an exact 0 and are snapped to it, so the
# symbolic derivation does not carry products of 1e-17 terms.
SNAP = 1e-12


# --- small geometry -------------------------------------------------------------------------


def rpy_matrix(rpy: Sequence[float]) -> np.ndarray:
    """URDF rotation of roll-pitch-yaw: R = Rz(yaw) Ry(pitch) Rx(roll) (fixed axes x, y, z)."""
    r, p, y = (float(v) for v in rpy)
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), \
        math.cos(y), math.sin(y)
    return np.array([[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                     [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                     [-sp, cp * sr, cp * cr]])


def matrix_rpy(rot: np.ndarray) -> tuple[float, float, float]:
    """Inverse of `rpy_matrix` (pitch in [-pi/2, pi/2]; at the poles roll takes it all)."""
    pitch = math.atan2(-rot[2, 0], math.hypot(rot[0, 0], rot[1, 0]))
    if math.hypot(rot[0, 0], rot[1, 0]) < 1e-12:  # gimbal lock: yaw and roll share one axis
        return (math.atan2(-rot[1, 2], rot[1, 1]), pitch, 0.0)
    return (math.atan2(rot[2, 1], rot[2, 2]), pitch, math.atan2(rot[1, 0], rot[0, 0]))


def unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def perpendicular(z: np.ndarray) -> np.ndarray:
    """A unit vector perpendicular to z, as close as possible to the root x axis (then y):
    any choice is exact; this one keeps round trips of z-up arms tidy."""
    for e in np.eye(3):
        v = e - (e @ z) * z
        if np.linalg.norm(v) > 1e-6:
            return unit(v)
    raise AssertionError("no perpendicular")  # pragma: no cover - unreachable for |z| = 1


def _angle(a: np.ndarray, b: np.ndarray, about: np.ndarray) -> float:
    """Signed angle turning unit a onto unit b about the unit axis `about` (a, b perp. to it)."""
    return math.atan2(float(np.cross(a, b) @ about), float(a @ b))


def _snap(x: float) -> float:
    return 0.0 if abs(x) < SNAP else float(x)


def _snap_angle(x: float) -> float:
    """Angles within SNAP of a multiple of pi/2 become that multiple (so derive's own snap of
    cos/sin to exact 0, +-1 applies)."""
    k = round(x / (math.pi / 2))
    return k * (math.pi / 2) if abs(x - k * (math.pi / 2)) < SNAP else float(x)


def clean(a: np.ndarray) -> np.ndarray:
    """Entries below SNAP relative to the largest one are rounding noise: make them 0."""
    scale = float(np.max(np.abs(a))) if a.size else 0.0
    out = np.where(np.abs(a) < SNAP * max(scale, 1e-300), 0.0, a)
    return out + 0.0  # turn -0.0 into 0.0


# --- Denavit-Hartenberg conversion ------------------------------------------------------------


@dataclass(frozen=True)
class DHFrames:
    """Standard-DH parameters of a chain and its frames at q = 0 (root frame):
    frame i has rotation rotations[i] (columns x_i, y_i, z_i) and origin origins[i],
    i = 0..n; params[i] = (a, alpha, d, theta) of joint i + 1."""

    params: tuple[tuple[float, float, float, float], ...]
    rotations: tuple[np.ndarray, ...]
    origins: tuple[np.ndarray, ...]


def _common_normal(o: np.ndarray, z1: np.ndarray, p: np.ndarray, z2: np.ndarray,
                   x_prev: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(x_i, o_i): the common normal from line (o, z1) to line (p, z2) and its foot on the
    second line. Parallel lines: the normal through o (d_i = 0); coincident: x_prev."""
    cross = np.cross(z1, z2)
    if np.linalg.norm(cross) < GEOM_TOL:  # parallel (or coincident) axes
        r = p - o
        r_perp = r - (r @ z1) * z1
        if np.linalg.norm(r_perp) < GEOM_TOL:
            return x_prev, o
        return unit(r_perp), o + r_perp
    w = o - p
    b, dd, e = z1 @ z2, z1 @ w, z2 @ w
    denom = 1.0 - b * b
    s, t = (b * e - dd) / denom, (e - b * dd) / denom
    c1, c2 = o + s * z1, p + t * z2
    gap = c2 - c1
    x = unit(gap) if np.linalg.norm(gap) > GEOM_TOL else unit(cross)
    return x, c2


def dh_frames(points: Sequence[Sequence[float]], axes: Sequence[Sequence[float]]) -> DHFrames:
    """Standard-DH description of the joint axis lines (point, unit direction) at q = 0."""
    n = len(axes)
    pts = [np.asarray(p, float) for p in points]
    z = [unit(np.asarray(u, float)) for u in axes] + [unit(np.asarray(axes[-1], float))]
    o, x = pts[0].copy(), perpendicular(z[0])
    rotations, origins, params = [np.column_stack([x, np.cross(z[0], x), z[0]])], [o], []
    for i in range(1, n + 1):
        if i < n:
            x_new, o_new = _common_normal(o, z[i - 1], pts[i], z[i], x)
        else:  # the last frame: z_n = z_{n-1}, same origin, no offsets
            x_new, o_new = x, o
        step = o_new - o
        a, d = float(step @ x_new), float(step @ z[i - 1])
        alpha = _angle(z[i - 1], z[i], x_new)
        theta = _angle(x, x_new, z[i - 1])
        params.append((_snap(a), _snap_angle(alpha), _snap(d), _snap_angle(theta)))
        o, x = o_new, x_new
        rotations.append(np.column_stack([x, np.cross(z[i], x), z[i]]))
        origins.append(o)
    return DHFrames(tuple(params), tuple(rotations), tuple(origins))
