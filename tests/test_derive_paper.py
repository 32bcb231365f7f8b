"""The paper's two-link arm against the textbook closed form (TEAM.md; Spong et al. 7.4.1).

Tolerance 1e-12, relative to each quantity's scale: both sides are a few dozen double
operations on O(1..100) numbers, so they agree to ~1e-14 relative; 1e-12 leaves room for
the derived form's different (unsimplified) association without hiding a wrong term (any
wrong coefficient is off by >= 1e-3 relative).
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

import derive

G0 = 9.81
REAL = dict(m=(0.60, 7.02), J=(4.50, 4.50), l=(1.66, 2.04))
NOMINAL = dict(m=(0.48, 6.30), J=(4.80, 5.10), l=(1.60, 2.00))


def closed_form(p, q, qd):
    m1, m2 = p["m"]
    J1, J2 = p["J"]
    l1, l2 = p["l"]
    r1, r2 = l1 / 2, l2 / 2
    c1, c2, s2 = np.cos(q[0]), np.cos(q[1]), np.sin(q[1])
    c12 = np.cos(q[0] + q[1])
    H11 = m1 * r1**2 + m2 * (l1**2 + r2**2 + 2 * l1 * r2 * c2) + J1 + J2
    H12 = m2 * (r2**2 + l1 * r2 * c2) + J2
    H22 = m2 * r2**2 + J2
    H = np.array([[H11, H12], [H12, H22]])
    h = m2 * l1 * r2 * s2
    Cqd = np.array([-h * (2 * qd[0] * qd[1] + qd[1] ** 2), h * qd[0] ** 2])
    g = np.array([(m1 * r1 + m2 * l1) * G0 * c1 + m2 * r2 * G0 * c12, m2 * r2 * G0 * c12])
    return H, Cqd, g


def _close(a, b, tol=1e-12):
    a, b = np.asarray(a, float), np.asarray(b, float)
    scale = max(1.0, float(np.max(np.abs(b))))
    assert np.max(np.abs(a - b)) <= tol * scale, (a, b)


@pytest.mark.parametrize("nominal, params", [(False, REAL), (True, NOMINAL)])
def test_paper_arm_matches_closed_form(nominal, params):
    arm = derive.paper_arm(nominal=nominal)
    assert arm.n == 2 and arm.kind == "planar"
    dyn = derive.derive_dynamics(arm)
    rng = np.random.default_rng(20261212)
    for _ in range(50):
        q = rng.uniform(-np.pi, np.pi, 2)
        qd = rng.uniform(-5, 5, 2)
        tau = rng.uniform(-100, 100, 2)
        H, Cqd, g = closed_form(params, q, qd)
        _close(dyn.mass_matrix(q), H)
        _close(dyn.coriolis(q, qd), Cqd)
        _close(dyn.gravity(q), g)
        _close(np.array(dyn.H(q)), H)
        _close(np.array(dyn.Cqd(q, qd)).ravel(), Cqd)
        _close(np.array(dyn.g(q)).ravel(), g)
        _close(np.array(dyn.C(q, qd)) @ qd, Cqd)
        qdd = np.linalg.solve(H, tau - Cqd - g)
        # forward: H is well conditioned here (cond < 1e3), so 1e-12 * cond bounds the solve
        _close(dyn.forward_dynamics(q, qd, tau), qdd, 1e-12 * np.linalg.cond(H))
        _close(np.array(dyn.forward(q, qd, tau)).ravel(), qdd, 1e-12 * np.linalg.cond(H))


def test_functions_accept_sx_and_mx_symbols():
    dyn = derive.derive_dynamics(derive.paper_arm())
    for kind in (ca.SX, ca.MX):
        q, qd, tau = kind.sym("q", 2), kind.sym("qd", 2), kind.sym("tau", 2)
        qdd = dyn.forward(q, qd, tau)
        out = dyn.H(q) @ qdd + dyn.Cqd(q, qd) + dyn.g(q) - tau
        f = ca.Function("residual", [q, qd, tau], [out])
        x = ([0.3, -1.1], [0.7, 2.0], [5.0, -3.0])
        assert np.max(np.abs(np.array(f(*x)))) < 1e-12 * 100
    assert dyn.H.name() == "H" and dyn.forward.n_in() == 3


def test_real_and_nominal_differ_and_named():
    real, nominal = derive.paper_arm(), derive.paper_arm(nominal=True)
    assert real.links[1].mass == 7.02 and nominal.links[1].mass == 6.30
    assert real.gravity == (0.0, -9.81, 0.0)
