"""Lagrangian dynamics of a serial chain in SymPy, as a straight-line program.

Equations (Spong, Hutchinson, Vidyasagar, "Robot Modeling and Control", ch. 7):

    T = 1/2 qd^T H(q) qd,  H = sum_i m_i Jv_i^T Jv_i + Jw_i^T R_i I_i R_i^T Jw_i     (7.49)
    V = -sum_i m_i g . p_ci(q),  g(q) = dV/dq = -sum_i m_i Jv_i^T g                    (7.57)
    c_ijk = 1/2 (dH_kj/dq_i + dH_ki/dq_j - dH_ij/dq_k),  C_kj = sum_i c_ijk qd_i       (7.63)

so that H qdd + C qd + g = tau, and Hdot - 2C is skew-symmetric (Christoffel form). Here
Jv_i, Jw_i are the linear and angular velocity Jacobians of link i's centre of mass and
frame, R_i its orientation and I_i its inertia about the com in link frame i: the kinetic
energy uses the full spatial velocity of every link, so spatial arms are right too.

Why a straight-line program instead of differentiating the Lagrangian as one expression:
nested trigonometric products swell under `diff` (measured: 32 s for a planar 4-link, 33 s
for a 3-DOF spatial arm). Here every intermediate quantity (frame entries, com positions,
Jacobian entries, H entries) is bound to a fresh symbol by `Program.let`, and total
derivatives are taken by the chain rule through those bindings (memoised), so no
expression is ever expanded or re-differentiated. Numeric link parameters are substituted
from the start. A final `sympy.cse` pass shares what the bindings did not.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import sympy as sp

from .arm import Arm, DHLink, FrameLink, PlanarLink
from .dh import rpy_matrix

# cos/sin of a DH twist below this are the rounding of cos(pi/2) etc. in double precision
# (|cos(fl(pi/2))| = 6.1e-17): snap them to exact 0 so the symbolic products stay small.
_TRIG_SNAP = 4 * 2.220446049250313e-16


class Program:
    """A straight-line program over joint symbols q: ordered bindings ``w_k = expr``.

    ``diff(expr, j)`` is the total derivative d expr / d q_j through all bindings.
    """

    def __init__(self, q: list[sp.Symbol]):
        self.q = q
        self.defs: dict[sp.Symbol, sp.Expr] = {}  # insertion order is a topological order
        self.deps: dict[sp.Symbol, frozenset[int]] = {}  # which q_j a binding depends on
        self._qindex = {s: j for j, s in enumerate(q)}
        self._d: dict[tuple[sp.Symbol, int], sp.Expr] = {}

    def depends(self, expr: sp.Expr) -> frozenset[int]:
        out: set[int] = set()
        for s in expr.free_symbols:
            if s in self._qindex:
                out.add(self._qindex[s])
            elif s in self.deps:
                out |= self.deps[s]
        return frozenset(out)

    def let(self, expr: sp.Expr) -> sp.Expr:
        """Bind a non-trivial expression to a fresh symbol; atoms stay inline."""
        expr = sp.sympify(expr)
        if expr.is_Atom or (expr.is_Mul and len(expr.args) == 2 and expr.args[0].is_Number
                            and expr.args[1].is_Atom):
            return expr
        sym = sp.Symbol(f"w{len(self.defs)}")
        self.defs[sym] = expr
        self.deps[sym] = self.depends(expr)
        return sym

    def set_derivative(self, sym: sp.Expr, j: int, value: sp.Expr) -> None:
        """Record a known derivative (e.g. d cos(t)/dq = -sin(t) dt/dq, reusing sin(t))."""
        if isinstance(sym, sp.Symbol) and sym in self.defs:
            self._d[(sym, j)] = value

    def diff(self, expr: sp.Expr, j: int) -> sp.Expr:
        """Total derivative of ``expr`` with respect to q_j (chain rule through bindings)."""
        if j not in self.depends(expr):
            return sp.Integer(0)
        out = sp.diff(expr, self.q[j])
        # Sorted so the numbering of new bindings (and generated source) is reproducible.
        for s in sorted(expr.free_symbols, key=str):
            if s in self.defs and j in self.deps[s]:
                out += sp.diff(expr, s) * self._dsym(s, j)
        return out

    def _dsym(self, s: sp.Symbol, j: int) -> sp.Expr:
        key = (s, j)
        if key not in self._d:
            self._d[key] = self.let(self.diff(self.defs[s], j))
        return self._d[key]


@dataclass(frozen=True)
class Derivation:
    """The derived model: bindings ``(symbol, expr)`` in evaluation order, and outputs
    H (n x n), C (n x n), Cqd (n), g (n) as expressions in q, qd and the bound symbols."""

    n: int
    q: tuple[sp.Symbol, ...]
    qd: tuple[sp.Symbol, ...]
    assignments: tuple[tuple[sp.Symbol, sp.Expr], ...]
    H: tuple[tuple[sp.Expr, ...], ...]
    C: tuple[tuple[sp.Expr, ...], ...] | None
    Cqd: tuple[sp.Expr, ...]
    g: tuple[sp.Expr, ...]
    seconds: float


def _trig(prog: Program, angle: sp.Expr) -> tuple[sp.Expr, sp.Expr]:
    """cos and sin of ``angle`` as bindings whose derivatives reuse each other."""
    c = prog.let(sp.cos(angle))
    s = prog.let(sp.sin(angle))
    for j in prog.depends(angle):
        da = sp.diff(angle, prog.q[j])  # angles are linear in q: da is a number
        prog.set_derivative(c, j, prog.let(-s * da))
        prog.set_derivative(s, j, prog.let(c * da))
    return c, s


def _num(x: float) -> sp.Expr:
    """A numeric parameter: exact 0 and +-1 stay exact (they prune products)."""
    if x == 0.0:
        return sp.Integer(0)
    if x in (1.0, -1.0):
        return sp.Integer(int(x))
    return sp.Float(x)


def _snap(x: float) -> float:
    return 0.0 if abs(x) < _TRIG_SNAP else (math.copysign(1.0, x)
                                            if abs(abs(x) - 1) < _TRIG_SNAP else x)


def _matmul(prog: Program, a: list[list], b: list[list]) -> list[list]:
    rows, inner, cols = len(a), len(b), len(b[0])
    return [[prog.let(sum((a[i][k] * b[k][j] for k in range(inner)), sp.Integer(0)))
             for j in range(cols)] for i in range(rows)]


@dataclass(frozen=True)
class _LinkKinematics:
    """World-frame quantities of one link: com position, orientation, and the inertia
    about the com as a world-frame matrix (None for planar: only I_zz matters)."""

    p_com: list[sp.Expr]
    rotation: list[list[sp.Expr]] | None
    inertia_world: list[list[sp.Expr]] | None
    inertia_zz: sp.Expr | None


def _planar_kinematics(prog: Program, arm: Arm) -> tuple[list[_LinkKinematics], list]:
    """Planar chain: link i at absolute angle phi_i = q_1 + ... + q_i; every joint axis is z."""
    q = prog.q
    out = []
    origin = [sp.Integer(0), sp.Integer(0), sp.Integer(0)]
    phi = sp.Integer(0)
    for i, link in enumerate(arm.links):
        assert isinstance(link, PlanarLink)
        phi = phi + q[i]
        c, s = _trig(prog, phi)
        along, across = (_num(x) for x in link.com)
        p = [prog.let(origin[0] + along * c - across * s),
             prog.let(origin[1] + along * s + across * c), sp.Integer(0)]
        out.append(_LinkKinematics(p, None, None, _num(link.inertia)))
        length = _num(link.length)
        origin = [prog.let(origin[0] + length * c), prog.let(origin[1] + length * s),
                  sp.Integer(0)]
    axes = [[sp.Integer(0), sp.Integer(0), sp.Integer(1)] for _ in arm.links]
    return out, axes


def _dh_kinematics(prog: Program, arm: Arm) -> tuple[list[_LinkKinematics], list]:
    """Standard DH: T_i = T_{i-1} Rot_z(theta) Trans_z(d) Trans_x(a) Rot_x(alpha); joint i
    acts along/about z_{i-1}, the third column of R_{i-1}."""
    q = prog.q
    zero, one = sp.Integer(0), sp.Integer(1)
    rot = [[one, zero, zero], [zero, one, zero], [zero, zero, one]]
    pos = [zero, zero, zero]
    out, axes = [], []
    for i, link in enumerate(arm.links):
        assert isinstance(link, DHLink)
        axes.append([rot[0][2], rot[1][2], rot[2][2]])
        if link.joint == "revolute":
            ct, st = _trig(prog, q[i] + _num(link.theta))
            d = _num(link.d)
        else:
            ct, st = _num(_snap(math.cos(link.theta))), _num(_snap(math.sin(link.theta)))
            d = q[i] + _num(link.d)
        ca, sa = _num(_snap(math.cos(link.alpha))), _num(_snap(math.sin(link.alpha)))
        a = _num(link.a)
        local_rot = [[ct, -st * ca, st * sa], [st, ct * ca, -ct * sa], [zero, sa, ca]]
        local_pos = [a * ct, a * st, d]
        new_pos = [prog.let(pos[r] + sum((rot[r][k] * local_pos[k] for k in range(3)), zero))
                   for r in range(3)]
        rot = _matmul(prog, rot, local_rot)
        pos = new_pos
        out.append(_spatial_link(prog, rot, pos, link))
    return out, axes


def _spatial_link(prog: Program, rot: list[list], pos: list, link: DHLink | FrameLink
                  ) -> _LinkKinematics:
    """Link i's com p = o_i + R_i c_i and its inertia in world axes R_i I_i R_i^T."""
    zero = sp.Integer(0)
    com = [_num(x) for x in link.com]
    p = [prog.let(pos[r] + sum((rot[r][k] * com[k] for k in range(3)), zero)) for r in range(3)]
    inertia = [[_num(x) for x in row] for row in link.inertia]
    ri = _matmul(prog, rot, inertia)
    world = [[None] * 3 for _ in range(3)]
    for r in range(3):
        for s in range(r, 3):
            world[r][s] = world[s][r] = prog.let(
                sum((ri[r][k] * rot[s][k] for k in range(3)), zero))
    return _LinkKinematics(p, rot, world, None)


def _frames_kinematics(prog: Program, arm: Arm) -> tuple[list[_LinkKinematics], list]:
    """URDF frames: T_i = T_{i-1} T_origin_i M_i(q_i), T_origin_i = (Rot_rpy(rpy_i), xyz_i).

    Revolute, Rodrigues about the unit axis k: R_o Rot(k, q) = A + cos(q) B + sin(q) D with
    the numeric A = R_o k k^T, B = R_o - A, D = R_o [k]x, so the local rotation is linear in
    cos and sin; the joint translates nothing. Prismatic: rotation R_o, translation
    xyz + R_o k q. Joint i's world axis is R_{i-1} R_o k. No parameter is fitted, so nearly
    parallel axes are as exact as any other (the DH conversion of `derive.dh` is not)."""
    zero, one = sp.Integer(0), sp.Integer(1)
    rot = [[one, zero, zero], [zero, one, zero], [zero, zero, one]]
    pos = [zero, zero, zero]
    out, axes = [], []
    for i, link in enumerate(arm.links):
        assert isinstance(link, FrameLink)
        r_o = rpy_matrix(link.rpy)
        k = [float(x) for x in link.axis]
        u = r_o @ k  # the axis in link frame i-1
        axes.append([prog.let(sum((rot[r][c] * _num(_snap(u[c])) for c in range(3)), zero))
                     for r in range(3)])
        xyz = [_num(x) for x in link.xyz]
        if link.joint == "revolute":
            ct, st = _trig(prog, prog.q[i])
            a = [[u[r] * k[c] for c in range(3)] for r in range(3)]
            skew = [[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]]
            d = [[sum(r_o[r][m] * skew[m][c] for m in range(3)) for c in range(3)]
                 for r in range(3)]
            local_rot = [[_num(_snap(a[r][c])) + ct * _num(_snap(r_o[r][c] - a[r][c]))
                          + st * _num(_snap(d[r][c])) for c in range(3)] for r in range(3)]
            local_pos = xyz
        else:
            local_rot = [[_num(_snap(r_o[r][c])) for c in range(3)] for r in range(3)]
            local_pos = [xyz[r] + _num(_snap(u[r])) * prog.q[i] for r in range(3)]
        pos = [prog.let(pos[r] + sum((rot[r][c] * local_pos[c] for c in range(3)), zero))
               for r in range(3)]
        rot = _matmul(prog, rot, local_rot)
        out.append(_spatial_link(prog, rot, pos, link))
    return out, axes


KINEMATICS = {"planar": _planar_kinematics, "dh": _dh_kinematics, "frames": _frames_kinematics}


def derive(arm: Arm) -> Derivation:
    """H, C (Christoffel form), C qd and g of ``arm`` (equations in the module docstring)."""
    start = time.perf_counter()
    n = arm.n
    prog, qd = start_program(n)
    zero = sp.Integer(0)
    links, axes = KINEMATICS[arm.kind](prog, arm)
    revolute = [j == "revolute" for j in arm.joint_types]
    grav = [_num(x) for x in arm.gravity]

    H = [[zero] * n for _ in range(n)]
    g = [zero] * n
    for i, (kin, link) in enumerate(zip(links, arm.links, strict=True)):
        m = _num(link.mass)
        # Linear velocity Jacobian of the com: columns d p_com / d q_j (zero for j > i).
        jv = [[prog.let(prog.diff(kin.p_com[r], j)) for j in range(n)] for r in range(3)]
        # Angular velocity Jacobian: z_{j-1} for revolute joints j <= i.
        jw = [[axes[j][r] if (j <= i and revolute[j]) else zero for j in range(n)]
              for r in range(3)]
        for j in range(n):
            g[j] += -m * sum((grav[r] * jv[r][j] for r in range(3)), zero)
            for k in range(j, n):
                lin = m * sum((jv[r][j] * jv[r][k] for r in range(3)), zero)
                if kin.inertia_zz is not None:
                    rot = kin.inertia_zz * jw[2][j] * jw[2][k]
                else:
                    rot = sum((jw[r][j] * kin.inertia_world[r][s] * jw[s][k]
                               for r in range(3) for s in range(3)), zero)
                H[j][k] += lin + rot
    H = [[prog.let(H[j][k]) if k >= j else None for k in range(n)] for j in range(n)]
    for j in range(n):
        for k in range(j):
            H[j][k] = H[k][j]
    g = [prog.let(x) for x in g]

    # dH[j][k][i] = d H_jk / d q_i, through the program's bindings.
    dH = [[[prog.diff(H[j][k], i) for i in range(n)] for k in range(n)] for j in range(n)]
    C = [[prog.let(sum((sp.Rational(1, 2) * (dH[k][j][i] + dH[k][i][j] - dH[i][j][k]) * qd[i]
                        for i in range(n)), zero))
          for j in range(n)] for k in range(n)]
    Cqd = [prog.let(sum((C[k][j] * qd[j] for j in range(n)), zero)) for k in range(n)]

    return finish(prog, qd, start, H, C, Cqd, g)


def start_program(n: int) -> tuple[Program, list[sp.Symbol]]:
    """An empty program over joint symbols q0.. (``prog.q``) and the speed symbols qd0.."""
    return Program([sp.Symbol(f"q{j}") for j in range(n)]), [sp.Symbol(f"qd{j}")
                                                             for j in range(n)]


def finish(prog: Program, qd: list[sp.Symbol], start: float, H: list[list], C: list[list] | None,
           Cqd: list, g: list) -> Derivation:
    """The `Derivation` of outputs H, C (None: not derived), C qd, g of ``prog``: the bindings
    they reach, shared by `_share`, and the seconds since ``start``."""
    outputs = [x for row in H for x in row] + [x for row in C or () for x in row] + Cqd + g
    assignments, alias = _share(prog, outputs)

    def out(x: sp.Expr) -> sp.Expr:
        return x.xreplace(alias) if alias else x

    return Derivation(
        n=len(prog.q), q=tuple(prog.q), qd=tuple(qd), assignments=assignments,
        H=tuple(tuple(out(x) for x in r) for r in H),
        C=None if C is None else tuple(tuple(out(x) for x in r) for r in C),
        Cqd=tuple(out(x) for x in Cqd), g=tuple(out(x) for x in g),
        seconds=time.perf_counter() - start)


def _share(prog: Program, outputs: list[sp.Expr]
           ) -> tuple[tuple[tuple[sp.Symbol, sp.Expr], ...], dict[sp.Symbol, sp.Expr]]:
    """Bindings reachable from the outputs, with sympy.cse sharing repeated subexpressions
    across them, in an order where every symbol is bound before it is used; and the
    substitution of the bindings that turned out to be plain aliases."""
    needed: set[sp.Symbol] = set()
    stack = [s for e in outputs for s in e.free_symbols if s in prog.defs]
    while stack:
        s = stack.pop()
        if s in needed:
            continue
        needed.add(s)
        stack.extend(t for t in prog.defs[s].free_symbols if t in prog.defs)
    syms = [s for s in prog.defs if s in needed]  # program order = topological
    exprs = [prog.defs[s] for s in syms]
    replacements, reduced = sp.cse(exprs, symbols=sp.numbered_symbols("x"), order="none")
    # The cse temporaries depend only on bound symbols and q, qd; bound symbols depend on
    # temporaries. Order both by a depth-first topological sort.
    bindings: dict[sp.Symbol, sp.Expr] = dict(replacements)
    bindings.update(zip(syms, reduced, strict=True))
    order: list[sp.Symbol] = []
    state: dict[sp.Symbol, int] = {}
    for root in [s for s, _ in replacements] + syms:
        _visit(root, bindings, state, order)
    # Copy propagation: a binding that is just another symbol or a number (cse leaves
    # `w8 = x1` when a whole binding was shared) is substituted into its users.
    alias: dict[sp.Symbol, sp.Expr] = {}
    kept = []
    for s in order:
        e = bindings[s].xreplace(alias) if alias else bindings[s]
        if e.is_Atom:
            alias[s] = e
        else:
            kept.append((s, e))
    return tuple(kept), alias


def _visit(root: sp.Symbol, bindings: dict, state: dict, order: list) -> None:
    """Iterative post-order DFS (recursion would overflow on long chains)."""
    if root in state:
        return
    stack = [(root, iter(sorted(
        (t for t in bindings[root].free_symbols if t in bindings), key=str)))]
    state[root] = 1
    while stack:
        node, children = stack[-1]
        for child in children:
            if child not in state:
                state[child] = 1
                stack.append((child, iter(sorted(
                    (t for t in bindings[child].free_symbols if t in bindings), key=str))))
                break
        else:
            stack.pop()
            state[node] = 2
            order.append(node)
