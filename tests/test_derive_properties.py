"""Properties of derived models for random valid arms (hypothesis) and the shipped arms,
each checked against an independent result:

* kinetic energy 1/2 qd^T H qd and gravity g against plain-NumPy forward kinematics
  (link velocities and angular velocities by finite differences of positions and rotation
  matrices, g as the finite-difference gradient of the potential) -- shares no code with
  the SymPy derivation;
* H symmetric positive definite;
* Hdot (finite differences) = C + C^T, hence x^T (Hdot - 2C) x = 0;
* energy conservation along a tight-tolerance scipy trajectory (tau = 0);
* forward dynamics round trip H qdd + C qd + g = tau;
* the NumPy path (generated Python source) and the CasADi path agree.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st
from scipy.integrate import solve_ivp

import derive
from derive import Arm, DHLink, PlanarLink

EPS = np.finfo(float).eps


# --- strategies -----------------------------------------------------------------------------
def _f(lo, hi):
    return st.floats(lo, hi, allow_nan=False, allow_infinity=False)


@st.composite
def planar_arms(draw, n):
    links = []
    for _ in range(n):
        length = draw(_f(0.1, 2.0))
        links.append(PlanarLink(length=length, mass=draw(_f(0.1, 5.0)),
                                com=(draw(_f(0.0, length)), draw(_f(-0.2, 0.2))),
                                inertia=draw(_f(0.01, 1.0))))
    gravity = draw(st.sampled_from([(0.0, -9.81, 0.0), (3.0, -8.0, 0.0), (0.0, 0.0, 0.0)]))
    return Arm(kind="planar", links=tuple(links), gravity=gravity)


def _rotation(a, b, c):
    ca, sa, cb, sb, cc, sc = math.cos(a), math.sin(a), math.cos(b), math.sin(b), \
        math.cos(c), math.sin(c)
    rz = np.array([[ca, -sa, 0], [sa, ca, 0], [0, 0, 1]])
    ry = np.array([[cb, 0, sb], [0, 1, 0], [-sb, 0, cb]])
    rx = np.array([[1, 0, 0], [0, cc, -sc], [0, sc, cc]])
    return rz @ ry @ rx


@st.composite
def inertias(draw, mass):
    # I = R diag(m (s_y + s_z), m (s_x + s_z), m (s_x + s_y)) R^T from second moments s of
    # the mass distribution: positive definite and inside the triangle inequality.
    s = [draw(_f(1e-3, 0.05)) for _ in range(3)]
    d = np.diag([mass * (s[1] + s[2]), mass * (s[0] + s[2]), mass * (s[0] + s[1])])
    r = _rotation(*(draw(_f(-math.pi, math.pi)) for _ in range(3)))
    inertia = r @ d @ r.T
    inertia = 0.5 * (inertia + inertia.T)
    return tuple(tuple(float(x) for x in row) for row in inertia)


@st.composite
def dh_arms(draw, n):
    links = []
    angle = st.sampled_from([0.0, math.pi / 2, -math.pi / 2, math.pi]) | _f(-math.pi, math.pi)
    for _ in range(n):
        mass = draw(_f(0.1, 5.0))
        links.append(DHLink(
            joint=draw(st.sampled_from(["revolute", "prismatic"])), a=draw(_f(-1.0, 1.0)),
            alpha=draw(angle), d=draw(_f(-0.5, 0.5)), theta=draw(angle), mass=mass,
            com=tuple(draw(_f(-0.3, 0.3)) for _ in range(3)), inertia=draw(inertias(mass))))
    gravity = draw(st.sampled_from([(0.0, 0.0, -9.81), (1.0, -2.0, -9.0), (0.0, 0.0, 0.0)]))
    return Arm(kind="dh", links=tuple(links), gravity=gravity)


SETTINGS = settings(max_examples=4, deadline=None, derandomize=True,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
SHIPPED = pytest.mark.parametrize("name", ["planar_3link", "ur5_like", "paper_2link"])


def states(arm: Arm, seed: int = 0, count: int = 3):
    rng = np.random.default_rng(seed)
    for _ in range(count):
        yield (rng.uniform(-math.pi, math.pi, arm.n), rng.uniform(-2, 2, arm.n),
               rng.uniform(-10, 10, arm.n))


# --- independent NumPy kinematics -----------------------------------------------------------
def link_frames(arm: Arm, q: np.ndarray):
    """[(centre of mass position, rotation matrix, inertia in link frame)] per link."""
    out = []
    if arm.kind == "planar":
        origin, phi = np.zeros(3), 0.0
        for link, qi in zip(arm.links, q, strict=True):
            phi += qi
            c, s = math.cos(phi), math.sin(phi)
            rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
            out.append((origin + rot @ np.array([*link.com, 0.0]), rot,
                        np.diag([0.0, 0.0, link.inertia])))
            origin = origin + link.length * rot[:, 0]
        return out
    t = np.eye(4)
    for link, qi in zip(arm.links, q, strict=True):
        theta = link.theta + (qi if link.joint == "revolute" else 0.0)
        d = link.d + (qi if link.joint == "prismatic" else 0.0)
        ct, st_, ca, sa = math.cos(theta), math.sin(theta), math.cos(link.alpha), \
            math.sin(link.alpha)
        a = np.array([[ct, -st_ * ca, st_ * sa, link.a * ct],
                      [st_, ct * ca, -ct * sa, link.a * st_],
                      [0.0, sa, ca, d], [0.0, 0.0, 0.0, 1.0]])
        t = t @ a
        out.append((t[:3, :3] @ np.array(link.com) + t[:3, 3], t[:3, :3].copy(),
                    np.array(link.inertia)))
    return out


H_FD = 1e-5  # central differences: truncation ~h^2 = 1e-10, rounding ~eps/h = 2e-11


def kinetic_energy(arm, q, qd):
    plus, minus = link_frames(arm, q + H_FD * qd), link_frames(arm, q - H_FD * qd)
    energy = 0.0
    for link, (p1, r1, inertia), (p0, r0, _), (_, r, _) in zip(
            arm.links, plus, minus, link_frames(arm, q), strict=True):
        v = (p1 - p0) / (2 * H_FD)
        omega_hat = (r1 - r0) / (2 * H_FD) @ r.T  # Rdot R^T = [omega]x
        omega = 0.5 * np.array([omega_hat[2, 1] - omega_hat[1, 2],
                                omega_hat[0, 2] - omega_hat[2, 0],
                                omega_hat[1, 0] - omega_hat[0, 1]])
        energy += 0.5 * link.mass * v @ v + 0.5 * omega @ (r @ inertia @ r.T) @ omega
    return energy


def potential(arm, q):
    g = np.array(arm.gravity)
    return -sum(link.mass * g @ p for link, (p, _, _) in zip(arm.links, link_frames(arm, q),
                                                              strict=True))


# --- checks (shared by the random and the shipped arms) -------------------------------------
def check_against_kinematics(arm, dyn):
    for q, qd, _ in states(arm, 1):
        H = dyn.mass_matrix(q)
        scale = np.max(np.abs(H)) * (qd @ qd)
        # finite-difference error ~1e-10 relative (H_FD above); 1e-7 leaves 1000x margin
        assert abs(0.5 * qd @ H @ qd - kinetic_energy(arm, q, qd)) <= 1e-7 * scale
        grad = np.array([(potential(arm, q + H_FD * e) - potential(arm, q - H_FD * e))
                         / (2 * H_FD) for e in np.eye(arm.n)])
        gscale = sum(link.mass for link in arm.links) * (np.linalg.norm(arm.gravity) + 1) * (
            1 + sum(abs(x) for x in np.ravel([[getattr(k, "length", 0), getattr(k, "a", 0),
                                               getattr(k, "d", 0)] for k in arm.links])))
        assert np.max(np.abs(dyn.gravity(q) - grad)) <= 1e-7 * gscale


def check_mass_matrix(arm, dyn):
    for q, _, _ in states(arm, 2):
        H = dyn.mass_matrix(q)
        assert np.array_equal(H, H.T)  # both triangles are the same bound symbol
        assert np.min(np.linalg.eigvalsh(H)) > 0
        np.linalg.cholesky(H)


def check_skew(arm, dyn):
    rng = np.random.default_rng(3)
    for q, qd, _ in states(arm, 3):
        h = 1e-6
        hdot = (dyn.mass_matrix(q + h * qd) - dyn.mass_matrix(q - h * qd)) / (2 * h)
        C = dyn.coriolis_matrix(q, qd)
        # central difference: truncation ~h^2 |H'''| |qd|^3 ~ 1e-12, rounding ~eps |H| / h
        # ~ 2e-10 |H|; 1e-7 |H| (1 + |qd|)^2 is far below any wrong Christoffel term.
        tol = 1e-7 * np.max(np.abs(dyn.mass_matrix(q))) * (1 + np.linalg.norm(qd)) ** 2
        assert np.max(np.abs(hdot - C - C.T)) <= tol
        x = rng.standard_normal(arm.n)
        assert abs(x @ (hdot - 2 * C) @ x) <= tol * (x @ x)
        # the vector C qd (Newton-Euler recursion) is the matrix (Christoffel symbols) times
        # qd, up to rounding: both are sums of terms ~ |dH/dq| |qd|^2 ~ |H| |qd|^2
        scale = (np.max(np.abs(C)) + np.max(np.abs(dyn.mass_matrix(q)))) * np.linalg.norm(qd)
        assert np.allclose(dyn.coriolis(q, qd), C @ qd, rtol=1e-12,
                           atol=1e-12 * scale * (1 + np.linalg.norm(qd)) * arm.n)


def check_round_trip_and_paths(arm, dyn):
    for q, qd, tau in states(arm, 4):
        qdd = dyn.forward_dynamics(q, qd, tau)
        H, cqd, g = dyn.mass_matrix(q), dyn.coriolis(q, qd), dyn.gravity(q)
        # a backward-stable solve leaves a residual ~ n eps |H| |qdd|
        scale = np.max(np.abs(H)) * np.max(np.abs(qdd)) + np.max(np.abs(tau - cqd - g))
        assert np.max(np.abs(H @ qdd + cqd + g - tau)) <= 1e3 * EPS * arm.n * scale
        qdd_ca = np.array(dyn.forward(q, qd, tau)).ravel()
        # the LDL^T and the LU solve differ by ~ cond(H) eps
        assert np.max(np.abs(qdd_ca - qdd)) <= 1e3 * EPS * np.linalg.cond(H) * (
            np.max(np.abs(qdd)) + 1e-300)
        # same program, evaluated by CasADi's VM and by Python floats: rounding only
        for ca_val, np_val in ((dyn.H(q), H), (dyn.Cqd(q, qd), cqd), (dyn.g(q), g),
                               (dyn.C(q, qd), dyn.coriolis_matrix(q, qd))):
            ca_val = np.array(ca_val).reshape(np_val.shape)
            assert np.max(np.abs(ca_val - np_val)) <= 1e-12 * (np.max(np.abs(np_val)) + 1)


def check_energy(arm, dyn, gravity: bool):
    """tau = 0: E = 1/2 qd^T H qd (+ V) is conserved. Without gravity we cancel g exactly
    by applying tau = g(q), which is the same ODE as the arm with zero gravity."""
    n = arm.n
    rng = np.random.default_rng(5)
    q0, qd0 = rng.uniform(-1, 1, n), rng.uniform(-1, 1, n)

    def rhs(_t, y):
        q, qd = y[:n], y[n:]
        tau = np.zeros(n) if gravity else dyn.gravity(q)
        return np.concatenate([qd, dyn.forward_dynamics(q, qd, tau)])

    def energy(y):
        q, qd = y[:n], y[n:]
        return 0.5 * qd @ dyn.mass_matrix(q) @ qd + (potential(arm, q) if gravity else 0.0)

    sol = solve_ivp(rhs, (0.0, 0.5), np.concatenate([q0, qd0]), method="DOP853",
                    rtol=1e-10, atol=1e-10, dense_output=False)
    assert sol.success
    e = np.array([energy(y) for y in sol.y.T])
    scale = max(np.max(np.abs(e)), 0.5 * qd0 @ dyn.mass_matrix(q0) @ qd0)
    # DOP853 at rtol = atol = 1e-10 keeps the state's global error ~1e-9 over this short,
    # non-stiff horizon, so E (smooth in the state) drifts ~1e-9 relative; a wrong
    # Coriolis/gravity term drifts O(1). 1e-6 separates the two with margin on both sides.
    assert np.max(np.abs(e - e[0])) <= 1e-6 * scale


# --- random arms ----------------------------------------------------------------------------
# One test per family runs every check on each example, so each random arm is derived once.
def check_all(arm: Arm, in_hypothesis: bool = True) -> None:
    if in_hypothesis:  # --hypothesis-show-statistics shows which chains were drawn
        event(f"n = {arm.n}, joints {''.join(j[0] for j in arm.joint_types)}")
    dyn = derive.derive_dynamics(arm)
    check_against_kinematics(arm, dyn)
    check_mass_matrix(arm, dyn)
    check_skew(arm, dyn)
    check_round_trip_and_paths(arm, dyn)
    check_energy(arm, dyn, gravity=False)
    check_energy(arm, dyn, gravity=True)


# n is a pytest parameter (hypothesis alone draws mostly n = 1), arms are drawn per n.
@pytest.mark.parametrize("n", [1, 2, 3, 4, 5])
@SETTINGS
@given(data=st.data())
def test_random_planar_arms(n, data):
    """planar n = 1..5: all properties of the module docstring."""
    check_all(data.draw(planar_arms(n)))


@pytest.mark.parametrize("n", [1, 2, 3, 4])
@SETTINGS
@given(data=st.data())
def test_random_dh_arms(n, data):
    """DH n = 1..4, revolute and prismatic joints, full inertias: all properties."""
    check_all(data.draw(dh_arms(n)))


# --- shipped arms ---------------------------------------------------------------------------
@SHIPPED
def test_shipped_arm_properties(name):
    check_all(derive.shipped_arm(name), in_hypothesis=False)
