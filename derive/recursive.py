"""The same Lagrangian dynamics by recursive rigid-body algorithms, written out in SymPy.

Lagrange equivalence: the Euler-Lagrange equations of a serial chain, H(q) qdd + C(q, qd) qd
+ g(q) = tau, are the joint projections of the Newton-Euler equations of its links (Luh,
Walker, Paul 1980; Featherstone, "Rigid Body Dynamics Algorithms", 2008, ch. 5-6), so

    C(q, qd) qd = RNEA(q, qd, qdd = 0) with gravity off        (Newton-Euler recursion)
    H(q)        = CRBA(q)                                       (composite rigid bodies)
    g(q)        = dV/dq, V = -sum_i m_i g . p_ci(q)             (as in `derive.derivation`)

give the same H, C qd and g as the Jacobian/Christoffel form of `derive.derivation` (checked
to 1e-12 by tests/test_derive_recursive.py) at O(n) (RNEA) and O(n^2) (CRBA) operations
instead of O(n^3) for the Christoffel sum. The C matrix itself has no recursive form here:
`derive.dynamics` derives it by the Christoffel symbols only when asked for.

Every arm kind becomes one uniform chain of bodies (`bodies`): body frame i follows from
body frame i-1 by a fixed transform (R_X, p_X) then the joint motion about/along the body's
constant unit axis k through its origin, R_i = R_X Rot(k, q_i) (revolute), p_i = p_X + R_X k
q_i (prismatic). Planar: R_X = 1, p_X = (L_{i-1}, 0, 0), k = z. URDF frames: (R_X, p_X) the
joint origin, body frame = link frame. Standard DH, T_i = Rot_z(q) F_i with the fixed F_i =
Rot_z(theta) Trans_z(d) Trans_x(a) Rot_x(alpha): body frame i is link frame i-1 moved by the
joint, X_i = F_{i-1}, and link i's com and inertia are moved into it by F_i.

Newton-Euler recursion in body coordinates (E_i = R_i^T), origin form (h = m c first moment,
I_O = I_c + m(|c|^2 1 - c c^T) inertia about the body origin):

    forward:  a_i  = E_i (a_{i-1} + wd_{i-1} x p_i + w_{i-1} x (w_{i-1} x p_i)),  a_0 = -g_vec
              w_i  = E_i w_{i-1} + k qd_i,   wd_i = E_i wd_{i-1} + (E_i w_{i-1}) x k qd_i  (rev.)
              w_i  = E_i w_{i-1}, wd_i = E_i wd_{i-1}, a_i += 2 w_i x k qd_i            (prism.)
              F_i  = m a_i + wd_i x h + w_i x (w_i x h),  N_i = I_O wd_i + w_i x I_O w_i + h x a_i
    backward: f_i = F_i + R_{i+1} f_{i+1},  n_i = N_i + R_{i+1} n_{i+1} + p_{i+1} x R_{i+1} f_{i+1}
              tau_i = k . n_i (revolute) or k . f_i (prismatic).

Composite rigid bodies: (M, h, I_O) of body i plus its descendants, moved into the parent's
frame by M += M', h += R h' + M' p, I_O += R I_O' R^T + M'(|p|^2 1 - p p^T) + 2 (p . h') 1
- h' p^T - p h'^T (h' = R h'); column i of H is the spatial force (n, f) = (I_O k, k x h)
(revolute) or (h x k, M k) (prismatic) carried down the chain by the force transform above,
H_ji = k_j . n (or k_j . f) at each ancestor j.

Every vector entry is bound to a symbol (`Program.let`), so the program stays a straight line
of small expressions; `derivation._share` runs `sympy.cse` on what the outputs reach.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import sympy as sp

from .arm import Arm, DHLink, FrameLink, PlanarLink
from .derivation import KINEMATICS, Derivation, Program, _num, _snap, _trig, finish, start_program
from .dh import rpy_matrix

Vec = list[sp.Expr]
_ZERO = sp.Integer(0)
# Entries of a computed numeric matrix this far below its largest entry are rounding noise of
# exact zeros (e.g. products with cos(pi/2)); they are dropped so the products stay sparse.
_NOISE = 8 * 2.220446049250313e-16


@dataclass(frozen=True)
class Body:
    """One body of the uniform chain: fixed transform from the previous body's frame
    (``rot_x`` numeric, ``pos_x``), unit joint axis ``axis`` in this body's frame, and the
    mass, first moment ``h`` = m c and inertia about the body origin ``inertia_o``."""

    revolute: bool
    rot_x: np.ndarray
    pos_x: np.ndarray
    axis: np.ndarray
    mass: float
    h: np.ndarray
    inertia_o: np.ndarray


def _clean(a: np.ndarray) -> np.ndarray:
    a = np.asarray(a, dtype=float)
    scale = float(np.abs(a).max()) if a.size else 0.0
    return np.where(np.abs(a) <= _NOISE * scale, 0.0, a)


def _body(revolute: bool, rot_x, pos_x, axis, mass: float, com, inertia_c) -> Body:
    com = np.asarray(com, dtype=float)
    i_o = np.asarray(inertia_c, dtype=float) + mass * (com @ com * np.eye(3) - np.outer(com, com))
    snap = np.vectorize(_snap)
    return Body(revolute, snap(np.asarray(rot_x, float)), _clean(pos_x), snap(np.asarray(axis)),
                float(mass), _clean(mass * com), _clean(0.5 * (i_o + i_o.T)))


def _dh_fixed(link: DHLink) -> tuple[np.ndarray, np.ndarray]:
    """F = Rot_z(theta) Trans_z(d) Trans_x(a) Rot_x(alpha) as (rotation, translation)."""
    ct, st = _snap(np.cos(link.theta)), _snap(np.sin(link.theta))
    ca, sa = _snap(np.cos(link.alpha)), _snap(np.sin(link.alpha))
    rot = np.array([[ct, -st * ca, st * sa], [st, ct * ca, -ct * sa], [0.0, sa, ca]])
    return rot, np.array([link.a * ct, link.a * st, link.d])


def bodies(arm: Arm) -> list[Body]:
    """The arm as the uniform chain of the module docstring."""
    out = []
    z = np.array([0.0, 0.0, 1.0])
    previous = (np.eye(3), np.zeros(3))
    for link in arm.links:
        revolute = link.joint == "revolute"
        if isinstance(link, PlanarLink):
            out.append(_body(revolute, np.eye(3), previous[1], z, link.mass,
                             (*link.com, 0.0), np.diag([0.0, 0.0, link.inertia])))
            previous = (np.eye(3), np.array([link.length, 0.0, 0.0]))
        elif isinstance(link, DHLink):
            rot_f, pos_f = _dh_fixed(link)
            com = rot_f @ np.asarray(link.com, float) + pos_f
            inertia = rot_f @ np.asarray(link.inertia, float) @ rot_f.T
            out.append(_body(revolute, previous[0], previous[1], z, link.mass, com, inertia))
            previous = (rot_f, pos_f)
        else:
            assert isinstance(link, FrameLink)
            out.append(_body(revolute, rpy_matrix(link.rpy), np.asarray(link.xyz, float),
                             np.asarray(link.axis, float), link.mass, link.com, link.inertia))
    return out


# ----------------------------------------------------------------------------------------
def _vec(x) -> Vec:
    return [_num(float(v)) for v in x]


def _mat(m) -> list[Vec]:
    return [_vec(row) for row in m]


def _dot(a: Vec, b: Vec) -> sp.Expr:
    return sum((a[r] * b[r] for r in range(3)), _ZERO)


def _cross(a: Vec, b: Vec) -> Vec:
    return [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]


def _add(*vs: Vec) -> Vec:
    return [sum((v[r] for v in vs), _ZERO) for r in range(3)]


def _scale(s: sp.Expr, v: Vec) -> Vec:
    return [s * x for x in v]


def _mv(m: list[Vec], v: Vec) -> Vec:
    return [sum((m[r][c] * v[c] for c in range(3)), _ZERO) for r in range(3)]


def _mtv(m: list[Vec], v: Vec) -> Vec:
    return [sum((m[c][r] * v[c] for c in range(3)), _ZERO) for r in range(3)]


class _Joint:
    """Body i's transform from its frame to its parent's: x_parent = R x + p, R = R_X J(q)."""

    def __init__(self, prog: Program, body: Body, q: sp.Symbol):
        self.prog, self.body = prog, body
        self.rot_x = _mat(body.rot_x)
        k = body.axis
        self.k = _vec(k)
        if body.revolute:
            c, s = _trig(prog, q)
            kk = np.outer(k, k)
            skew = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
            self.joint = [[_num(_snap(kk[r, m])) + c * _num(_snap(1.0 * (r == m) - kk[r, m]))
                           + s * _num(_snap(skew[r, m])) for m in range(3)] for r in range(3)]
            self.p = _vec(body.pos_x)
        else:
            self.joint = None
            slide = body.rot_x @ k
            self.p = [prog.let(_num(float(body.pos_x[r])) + _num(_snap(slide[r])) * q)
                      for r in range(3)]

    def let(self, v: Vec) -> Vec:
        return [self.prog.let(x) for x in v]

    def to_child(self, v: Vec) -> Vec:
        """E v = J^T R_X^T v, in the body's coordinates."""
        u = self.let(_mtv(self.rot_x, v))
        return self.let(_mtv(self.joint, u)) if self.joint else u

    def to_parent(self, v: Vec) -> Vec:
        """R v = R_X J v, in the parent's coordinates."""
        u = self.let(_mv(self.joint, v)) if self.joint else v
        return self.let(_mv(self.rot_x, u))

    def rotate_inertia(self, m: list[Vec]) -> list[Vec]:
        """R M R^T of a symmetric 3x3 M (upper triangle computed, mirrored)."""
        for a in ([self.joint] if self.joint else []) + [self.rot_x]:
            am = [[self.prog.let(sum((a[r][k] * m[k][c] for k in range(3)), _ZERO))
                   for c in range(3)] for r in range(3)]
            out = [[_ZERO] * 3 for _ in range(3)]
            for r in range(3):
                for c in range(r, 3):
                    out[r][c] = out[c][r] = self.prog.let(
                        sum((am[r][k] * a[c][k] for k in range(3)), _ZERO))
            m = out
        return m


def rnea_bias(prog: Program, chain: list[Body], joints: list[_Joint], qd: list[sp.Symbol],
              gravity: Vec) -> list[sp.Expr]:
    """RNEA(q, qd, qdd = 0) with gravitational acceleration ``gravity``: C qd (+ g)."""
    n = len(chain)
    w, wd, a = [_ZERO] * 3, [_ZERO] * 3, [-x for x in gravity]
    forces, moments = [], []
    for i, (body, jt) in enumerate(zip(chain, joints, strict=True)):
        p = jt.p
        a = jt.to_child(_add(a, _cross(wd, p), _cross(w, jt.let(_cross(w, p)))))
        w_in, wd = jt.to_child(w), jt.to_child(wd)
        if body.revolute:
            w = jt.let(_add(w_in, _scale(qd[i], jt.k)))
            wd = jt.let(_add(wd, _scale(qd[i], _cross(w_in, jt.k))))
        else:
            w = w_in
            a = jt.let(_add(a, _scale(2 * qd[i], _cross(w, jt.k))))
        h, i_o = _vec(body.h), _mat(body.inertia_o)
        i_w = jt.let(_mv(i_o, w))
        forces.append(jt.let(_add(_scale(_num(body.mass), a), _cross(wd, h),
                                  _cross(w, jt.let(_cross(w, h))))))
        moments.append(jt.let(_add(_mv(i_o, wd), _cross(w, i_w), _cross(h, a))))
    tau = [_ZERO] * n
    f, m = [_ZERO] * 3, [_ZERO] * 3
    for i in reversed(range(n)):
        jt = joints[i]
        f = jt.let(_add(forces[i], f))
        m = jt.let(_add(moments[i], m))
        tau[i] = prog.let(_dot(jt.k, m if chain[i].revolute else f))
        if i > 0:
            f = jt.to_parent(f)
            m = jt.let(_add(jt.to_parent(m), _cross(jt.p, f)))
    return tau


def crba(prog: Program, chain: list[Body], joints: list[_Joint]) -> list[list[sp.Expr]]:
    """H(q) by composite rigid bodies (module docstring)."""
    n = len(chain)
    mass = [_num(b.mass) for b in chain]
    h = [_vec(b.h) for b in chain]
    i_o = [_mat(b.inertia_o) for b in chain]
    for i in reversed(range(1, n)):
        jt, p = joints[i], joints[i].p
        hp = jt.to_parent(h[i])
        rot = jt.rotate_inertia(i_o[i])
        ph = 2 * _dot(p, hp)
        pp = mass[i] * _dot(p, p)
        parent = i_o[i - 1]
        new = [[_ZERO] * 3 for _ in range(3)]
        for r in range(3):
            for c in range(r, 3):
                new[r][c] = new[c][r] = prog.let(
                    parent[r][c] + rot[r][c] + (pp + ph if r == c else _ZERO)
                    - mass[i] * p[r] * p[c] - hp[r] * p[c] - p[r] * hp[c])
        i_o[i - 1] = new
        mass[i - 1] = mass[i - 1] + mass[i]
        h[i - 1] = jt.let(_add(h[i - 1], hp, _scale(mass[i], p)))
    H = [[_ZERO] * n for _ in range(n)]
    for i in range(n):
        k = joints[i].k
        if chain[i].revolute:
            m, f = joints[i].let(_mv(i_o[i], k)), joints[i].let(_cross(k, h[i]))
        else:
            m, f = joints[i].let(_cross(h[i], k)), _scale(mass[i], k)
        H[i][i] = prog.let(_dot(k, m if chain[i].revolute else f))
        for j in reversed(range(i)):
            jt = joints[j + 1]
            f = jt.to_parent(f)
            m = jt.let(_add(jt.to_parent(m), _cross(jt.p, f)))
            H[j][i] = H[i][j] = prog.let(_dot(joints[j].k, m if chain[j].revolute else f))
    return H


def gravity_torques(prog: Program, arm: Arm) -> list[sp.Expr]:
    """g = dV/dq, V = -sum_i m_i g . p_ci, through the link kinematics of `derive.derivation`
    (cheaper than an RNEA pass: only com positions, no forces)."""
    links, _ = KINEMATICS[arm.kind](prog, arm)
    grav = [_num(x) for x in arm.gravity]
    potential = sum((-_num(link.mass) * _dot(grav, kin.p_com)
                     for kin, link in zip(links, arm.links, strict=True)), _ZERO)
    return [prog.let(prog.diff(potential, j)) for j in range(arm.n)]


def derive_recursive(arm: Arm) -> Derivation:
    """H (CRBA), C qd (RNEA, qdd = 0, no gravity) and g of ``arm``; ``C`` is None."""
    start = time.perf_counter()
    prog, qd = start_program(arm.n)
    chain = bodies(arm)
    joints = [_Joint(prog, b, q) for b, q in zip(chain, prog.q, strict=True)]
    H = crba(prog, chain, joints)
    cqd = rnea_bias(prog, chain, joints, qd, [_ZERO] * 3)
    return finish(prog, qd, start, H, None, cqd, gravity_torques(prog, arm))
