"""The discrete-time RMFC step (rmfc_codegen.discrete, issue 11): the explicit form is the
exported step's mathematics bit for bit; the implicit robust term solves its scalar
equation; the box holds after every step; a saturated joint does not adapt."""

from __future__ import annotations

import functools

import casadi as ca
import numpy as np
import pytest

import derive
from rmfc_codegen import discrete, export, initialise, laws
from rmfc_codegen.build import build_controller
from rmfc_codegen.experiments import sampled_loop
from rmfc_codegen.export import ExportOptions


@functools.cache
def paper_controller(rule_base: str = "per-joint"):
    config = export.config_for(derive.paper_arm(), ExportOptions(rule_base=rule_base))
    return build_controller(config)


def random_inputs(controller, rng, scale=1.0, discretisation="explicit"):
    theta0 = initialise.random_theta0(controller.config, 0)
    z = discrete.initial_z(controller, theta0, discretisation)
    z[: 2 * controller.n] += scale * rng.normal(size=2 * controller.n)
    if discretisation == "implicit":  # the disturbance estimate and the last prediction
        z[-2 * controller.n:] = scale * rng.normal(size=2 * controller.n)
    xbar = np.asarray(controller.config.reference.q0 + controller.config.reference.qd0, float)
    return z, xbar + scale * rng.normal(size=2 * controller.n), theta0


@pytest.mark.parametrize("rule_base", ["per-joint", "grid"])
def test_explicit_is_the_exported_step_bit_for_bit(rule_base):
    """The explicit step from the controller's Functions (`export.sampled_step`, the
    explicit package's reference) and from `controller_terms` + laws (the path of the
    implicit and clamped steps, here with limits that never bind): the same bits."""
    c = paper_controller(rule_base)
    ours = discrete.discrete_step(c, 1e-3, "explicit", effort=np.full(c.n, np.inf))
    theirs = export.sampled_step(c, 1e-3)
    rng = np.random.default_rng(1)
    for k in range(20):
        z, xbar, theta0 = random_inputs(c, rng, scale=0.3 * (k % 4))
        t = 0.37 * k
        a, b = ours(z, xbar, t, theta0), theirs(z, xbar, t, theta0)
        assert np.array_equal(np.asarray(a[0]), np.asarray(b[0]))
        assert np.array_equal(np.asarray(a[1]), np.asarray(b[1]))


def bisection_root(s_pred, kappa, slope):
    lo, hi = np.minimum(0.0, s_pred), np.maximum(0.0, s_pred)
    for _ in range(200):
        mid = (lo + hi) / 2
        below = mid + kappa * np.tanh(slope * mid) - s_pred < 0
        lo, hi = np.where(below, mid, lo), np.where(below, hi, mid)
    return (lo + hi) / 2


def test_implicit_sliding_solves_its_equation_for_every_gain():
    sp, kp, sl = ca.MX.sym("sp"), ca.MX.sym("k"), ca.MX.sym("a")
    solve = ca.Function("solve", [sp, kp, sl], [discrete.implicit_sliding(sp, kp, sl)])
    for gain in np.logspace(-3, 6, 40):  # kappa * slope
        s_pred = np.linspace(-3 * gain - 5, 3 * gain + 5, 201)
        got = np.asarray(solve(s_pred, gain, 1.0)).ravel()
        want = bisection_root(s_pred, gain, 1.0)
        assert np.max(np.abs(np.tanh(got) - np.tanh(want))) < 1e-13
        assert np.all(np.abs(got) <= np.abs(s_pred) + 1e-12)  # between 0 and s_pred
    # the sign limit: a steep layer gives Acary-Brogliato's projection
    got = np.asarray(solve(np.array([0.5, 2.0, -3.0]), 1.0, 1e9)).ravel()
    assert np.allclose(got, [0.0, 1.0, -2.0], atol=1e-8)


def test_coupling_factor_of_two_joints_in_closed_form():
    h = np.array([[59.9, 23.7], [23.7, 11.8]])
    g = np.linalg.inv(h)
    want = 1 + np.sqrt(g[0, 1] * g[1, 0] / (g[0, 0] * g[1, 1]))  # eigenvalues 1 +- sqrt(.)
    q = ca.MX.sym("q", 2)
    mass = ca.Function("H", [q], [ca.DM(h)])
    assert discrete.coupling_factor(mass, np.zeros((3, 2))) == pytest.approx(want, rel=1e-12)
    assert discrete.coupling_factor(ca.Function("I", [q], [ca.DM.eye(2)]), np.zeros(2)) == 1


def test_error_transition_is_the_matrix_exponential():
    a = laws.error_matrix(-1.0, -4.0)
    w, v = np.linalg.eig(a)
    for ts in (5e-5, 1e-3, 4e-3, 0.5):
        want = (v @ np.diag(np.exp(w * ts)) @ np.linalg.inv(v)).real
        assert np.allclose(discrete.error_transition(a, ts), want, rtol=1e-13, atol=1e-15)


def test_implicit_torque_uses_the_implicit_robust_term():
    """tau of the implicit step against eq. 15 evaluated by hand with varphi from the root
    of s + rho kappa tanh(s phi / eps) = s~ + delta (bisection), delta = delta_prev +
    lambda (s - s^), and the step's memory [delta; root]."""
    c = paper_controller()
    ts, ad, rho, lam = 2e-3, c.config.adaptation, 1.7, discrete.DISTURBANCE_GAIN
    step = discrete.discrete_step(c, ts, "implicit", coupling=rho)
    rng = np.random.default_rng(3)
    n, n_th = c.n, c.n * c.n_theta
    for _ in range(5):
        z, xbar, theta0 = random_inputs(c, rng, 0.2, "implicit")
        t = 1.3
        qm, qdm, theta = z[:n], z[n:2 * n], z[2 * n:2 * n + n_th]
        vartheta = z[2 * n + n_th:3 * n + n_th]
        tau_expl = np.asarray(c.control(xbar, qm, qdm, theta, vartheta, t)).ravel()
        _, phi = (np.asarray(v) for v in c.firing(xbar))
        phi = phi.ravel()
        ghat = np.asarray(c.ghat(xbar, theta)).ravel()
        e = xbar[:n] - qm, xbar[n:] - qdm
        s = c.P[:, 1, 0] * e[0] + c.P[:, 1, 1] * e[1]
        rows = discrete.prediction_rows(c, ts)
        delta = z[-2 * n:-n] + lam * (s - z[-n:])
        s_pred = rows[:, 0] * e[0] + rows[:, 1] * e[1] + delta
        kappa = rho * ts * c.P[:, 1, 1] * vartheta * phi
        root = bisection_root(s_pred, kappa, phi / ad.eps)
        # tau differs from explicit only by the robust term
        want = tau_expl + vartheta * phi * (np.tanh(s * phi / ad.eps)
                                            - np.tanh(root * phi / ad.eps)) / ghat
        z_next, got = (np.asarray(v).ravel() for v in step(z, xbar, t, theta0))
        assert np.allclose(got, want, rtol=1e-9, atol=1e-9)
        assert np.allclose(z_next[-2 * n:], np.r_[delta, root], rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("discretisation", discrete.DISCRETISATIONS)
def test_box_holds_after_every_step_for_outlier_inputs(discretisation):
    c = paper_controller()
    step = discrete.discrete_step(c, 1e-2, discretisation)
    lower, upper = discrete.step_box(c)
    rng = np.random.default_rng(7)
    z, _, theta0 = random_inputs(c, rng, 1.0, discretisation)
    for k in range(60):
        xbar = rng.normal(size=2 * c.n) * (100.0 if k % 3 else 1.0)
        z = np.asarray(step(z, xbar, 0.01 * k, theta0)[0]).ravel()
        part = z[2 * c.n: 2 * c.n + lower.size]
        assert np.all(part >= lower) and np.all(part <= upper)


def test_saturated_joint_keeps_its_parameters():
    c = paper_controller()
    n, n_th = c.n, c.n_theta
    effort = np.array([1e-3, 1e6])  # joint 1 always saturates, joint 2 never
    step = discrete.discrete_step(c, 1e-3, "implicit", effort=effort)
    free = discrete.discrete_step(c, 1e-3, "implicit")
    rng = np.random.default_rng(5)
    z, xbar, theta0 = random_inputs(c, rng, 0.5, "implicit")
    z_next, tau = (np.asarray(v).ravel() for v in step(z, xbar, 0.5, theta0))
    lower, upper = discrete.step_box(c)
    held = np.clip(z[2 * n: 2 * n + lower.size], lower, upper)
    assert abs(tau[0]) == pytest.approx(1e-3)
    assert np.array_equal(z_next[2 * n:2 * n + n_th], held[:n_th])  # joint 1's theta held
    assert z_next[2 * n + lower.size - 2] == held[-2]  # and its vartheta
    moved = np.asarray(free(z, xbar, 0.5, theta0)[0]).ravel()
    assert not np.array_equal(moved[2 * n:2 * n + n_th], held[:n_th])  # it would have moved


def test_design_coupling_of_the_paper_arm_along_its_reference():
    """rho of the nominal arm along qM (the exported step's own RK4 reference, every 10 ms
    over 10 s) against the closed form 1 + sqrt(G12 G21 / (G11 G22)) of two joints."""
    c = paper_controller()
    dyn = derive.derive_dynamics(derive.paper_arm(nominal=True))
    rho = discrete.design_coupling(c, dyn.H)
    qs = sampled_loop.reference_trajectory(c, 1000, discrete.DESIGN_PERIOD)
    want = max(1 + np.sqrt(g[0, 1] * g[1, 0] / (g[0, 0] * g[1, 1]))
               for g in (np.linalg.inv(dyn.mass_matrix(q)) for q in qs))
    assert rho == pytest.approx(want, rel=1e-12) and 1.7 < rho < 1.9
