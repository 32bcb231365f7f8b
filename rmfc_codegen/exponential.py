"""The plant block's linear algebra for the stiff integrators (`rmfc_codegen.stiff`): ROS2's
W^-1 on the plant block (`plant_solve`, `solve_small`), and the matrix functions of the
exponential integrator of the closed loop's stiff block (method "etd2"; derivation in
docs/exponential-layer.md): phi_1 and phi_2 of h L, L = J's plant block [[0, I],
[B diag(a), B diag(d)]] through eq. 15's robust term (2n x 2n), as one fixed CasADi SX
formula (so it generates C and gives the same bits every run).

phi_0(z) = e^z, phi_1(z) = (e^z - 1) / z, phi_2(z) = (e^z - 1 - z) / z^2, as matrix
functions. They are the top block row of the exponential of the augmented matrix
M = [[A, I, 0], [0, 0, I], [0, 0, 0]]:  e^M = [[e^A, phi_1(A), phi_2(A)], [0, I, I], [0, 0, I]]
(Al-Mohy and Higham 2011, Theorem 2.1). `phi_blocks` scales (M / 2^s), sums the Taylor series
of each block to degree TAYLOR_DEGREE and squares s = SQUARINGS times in the block form

    T(tau) = e^{tau M} = [[E, X, Y], [0, I, tau I], [0, 0, I]],
    T(2 tau) = T(tau)^2 = [[E^2, E X + X, E Y + tau X + Y], [0, I, 2 tau I], [0, 0, I]],

three m x m products per squaring (m = 2n), never the 3m x 3m matrix.

Accuracy bound: after scaling, ||tau A||_1 <= THETA_MAX when ||A||_1 <= NORM_MAX = 2^s
THETA_MAX, and there the truncated Taylor series of each phi_k (k = 0, 1, 2) is off by at
most THETA_MAX^(K+1) / (K+1)! * e^THETA_MAX ~ 3e-14 (K = TAYLOR_DEGREE), relative to
||phi_k|| >= 1 / (k+1)!-ish; the squarings add rounding of order s * eps * ||e^A||. Along the
paper's runs at 1/64 ms, ||h L||_1 stays below 60 (docs/exponential-layer.md); the bound
NORM_MAX = 128 leaves a factor two. Beyond it the error grows smoothly (THETA 1: 2e-10).
"""

from __future__ import annotations

import math

import casadi as ca

# Taylor degree of each block after scaling; THETA_MAX^(K+1)/(K+1)! = 2e-14 at K = 12.
TAYLOR_DEGREE = 12
# Squarings: ||A / 2^s||_1 <= THETA_MAX for ||A||_1 <= NORM_MAX = 2^s THETA_MAX = 128.
SQUARINGS = 8
THETA_MAX = 0.5
NORM_MAX = 2.0**SQUARINGS * THETA_MAX
# Up to this order of L (2n, n joints) `etd_factors` is unrolled SX (straight-line C, the
# fastest for the paper arm's 4 x 4); above it MX, whose products generate loops: for a
# 6-joint arm's 12 x 12 the unrolled factors are 108 000 instructions, 2.5 MB of C and 2.5
# minutes of gcc -O2, the MX ones a few kB.
MAX_UNROLLED_ORDER = 6


def phi_blocks(a: ca.SX | ca.MX, squarings: int = SQUARINGS,
               degree: int = TAYLOR_DEGREE) -> tuple:
    """(e^A, phi_1(A), phi_2(A)) of a square SX or MX matrix A by scaling and squaring of
    the augmented matrix's block form (module docstring)."""
    kind = type(a)
    m = a.shape[0]
    tau = 2.0**-squarings
    a_s = tau * a
    powers = [kind.eye(m)]
    for _ in range(degree):
        powers.append(ca.mtimes(powers[-1], a_s))

    def series(k: int) -> ca.SX | ca.MX:  # sum_j (tau A)^j / (j + k)!, j + k <= degree
        return sum((powers[j] / math.factorial(j + k) for j in range(degree + 1 - k)),
                   kind.zeros(m, m))
    e, x, y = series(0), tau * series(1), tau**2 * series(2)
    for _ in range(squarings):
        e, x, y = ca.mtimes(e, e), ca.mtimes(e, x) + x, ca.mtimes(e, y) + tau * x + y
        tau *= 2.0
    return e, x, y


def plant_matrix(a: ca.SX | ca.MX, d: ca.SX | ca.MX, b: ca.SX | ca.MX) -> ca.SX | ca.MX:
    """L = [[0, I], [B diag(a), B diag(d)]], the plant block of the closed loop's Jacobian
    through eq. 15's robust term (`stiff.stiff_terms` gives a, d, B)."""
    n, kind = a.shape[0], type(a)
    return ca.vertcat(ca.horzcat(kind.zeros(n, n), kind.eye(n)),
                      ca.horzcat(ca.mtimes(b, ca.diag(a)), ca.mtimes(b, ca.diag(d))))


def etd_factors(n: int, step: float, name: str = "etd_factors") -> ca.Function:
    """(a, d, B) -> (phi_1(h L), phi_2(h L)), each 2n x 2n (L: `plant_matrix`); unrolled SX
    up to MAX_UNROLLED_ORDER, MX above it."""
    kind = ca.SX if 2 * n <= MAX_UNROLLED_ORDER else ca.MX
    a, d = kind.sym("a", n), kind.sym("d", n)
    b = kind.sym("B", n, n)
    _, p1, p2 = phi_blocks(step * plant_matrix(a, d, b))
    return ca.Function(name, [a, d, b], [p1, p2], ["a", "d", "B"], ["phi1", "phi2"])


def etd2_combine(k1: ca.MX, r2: ca.MX, p1: ca.MX, p2: ca.MX) -> ca.MX:
    """The plant block's increment / h of an ETD2RK step (Cox and Matthews 2002),
    x_{n+1} = x_n + h [(2 I - phi_1) k1 + phi_2 (f1 - f0)], k1 = phi_1 f0, r2 = f1 - f0
    (docs/exponential-layer.md: the remainder's difference N(a) - N(x) = r2 - h L k1, and
    h phi_2(h L) h L = h (phi_1(h L) - I))."""
    return 2 * k1 - ca.mtimes(p1, k1) + ca.mtimes(p2, r2)


def solve_small(m: ca.MX, b: ca.MX) -> ca.MX:
    """m^-1 b for a small dense n x n m by Gaussian elimination without pivoting, unrolled
    (n is the number of joints). Safe for ROS2's plant matrix: it is similar by a positive
    diagonal to I + c D^1/2 H^-1 D^1/2 (symmetric positive definite), so every leading
    principal minor is positive (`plant_solve`)."""
    n = m.shape[0]
    rows = [[m[i, j] for j in range(n)] for i in range(n)]
    rhs = [b[i] for i in range(n)]
    for k in range(n):
        for i in range(k + 1, n):
            f = rows[i][k] / rows[k][k]
            rows[i] = [rows[i][j] - f * rows[k][j] for j in range(n)]
            rhs[i] = rhs[i] - f * rhs[k]
    out = [None] * n
    for i in reversed(range(n)):
        acc = rhs[i]
        for j in range(i + 1, n):
            acc = acc - rows[i][j] * out[j]
        out[i] = acc / rows[i][i]
    return ca.vertcat(*out)


def plant_solve(r1: ca.MX, r2: ca.MX, a: ca.MX, d: ca.MX, b: ca.MX, c: float) -> tuple:
    """(u, v) solving W [u; v] = [r1; r2] on the plant block, W = [[I, -c I], [-c B diag(a),
    I - c B diag(d)]] (c = gamma h): v = (I - c B diag(d + c a))^-1 (r2 + c B (a * r1)),
    u = r1 + c v."""
    n = r1.shape[0]
    m = ca.DM.eye(n) - c * b * ca.repmat((d + c * a).T, n, 1)
    v = solve_small(m, r2 + c * ca.mtimes(b, a * r1))
    return r1 + c * v, v
