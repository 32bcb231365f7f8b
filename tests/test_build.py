"""Controller (eq. 15), adaptation law (eqs. 24-28) and closed loop of build.py, each checked
against an independent computation."""

from __future__ import annotations

import itertools
from dataclasses import replace
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

import derive
from rmfc_codegen.build import (
    build_closed_loop,
    build_controller,
    error_matrix,
    initial_state,
    lyapunov_matrices,
    projection,
)
from rmfc_codegen.config import (
    Adaptation,
    ConfigError,
    Disturbance,
    Labels,
    Noise,
    paper_config,
    validate_config,
)
from rmfc_codegen.fuzzy import alpha_cut_centroid, centre_average
from rmfc_codegen.simulate import simulate

LABELS3 = Labels(centres=(-1.5, 0.0, 1.5), widths=(1.0, 1.0, 1.0))


@pytest.fixture(scope="module")
def paper_dynamics():
    return derive.derive_dynamics(derive.paper_arm())


def small_config(**changes):
    """n = 2, K = 3 labels per input (grid: N = 81), paper gains unless changed."""
    return replace(paper_config(), labels=(LABELS3,) * 4, **changes)


def numpy_firing(xbar, labels, inputs):
    """Independent firing strengths: explicit products over every label combination."""
    mu = []
    for picks in itertools.product(*[range(labels[k].count) for k in inputs]):
        value = 1.0
        for k, label in zip(inputs, picks, strict=True):
            value *= np.exp(-((xbar[k] - labels[k].centres[label]) ** 2) / labels[k].widths[label])
        mu.append(value)
    return np.array(mu)


def _flat(value):
    return np.asarray(value, dtype=float).ravel()


def random_theta(rng, config, rules):
    ad = config.adaptation
    parts = []
    for i in range(config.n):
        parts.append(rng.uniform(-ad.beta_max[i], ad.beta_max[i], rules) / 10)
        parts.append(rng.uniform(ad.omega_min[i], ad.omega_max[i], rules + 1))
    return np.concatenate(parts)


# --- error dynamics ------------------------------------------------------------------------


def test_lyapunov_matrices_solve_the_lyapunov_equation():
    config = paper_config()
    p = lyapunov_matrices(config)
    for i in range(config.n):
        a = np.array([[0.0, 1.0], [config.reference.l1[i], config.reference.l2[i]]])
        q = config.adaptation.q_weight[i] * np.eye(2)
        np.testing.assert_allclose(a.T @ p[i] + p[i] @ a, -q, atol=1e-12)
        assert np.allclose(p[i], p[i].T)
        assert np.all(np.linalg.eigvalsh(p[i]) > 0)


def test_error_matrix_is_hurwitz_for_the_papers_lambda():
    ref = paper_config().reference
    for l1, l2 in zip(ref.l1, ref.l2, strict=True):
        assert np.all(np.linalg.eigvals(error_matrix(l1, l2)).real < 0)


# --- controller ----------------------------------------------------------------------------


def test_centre_average_of_all_rules_equals_the_control_law():
    # eq. 13 over the N + 1 credited rules with their alpha-cut centroids (eq. 12), beta =
    # -omega c and the always-firing rule's singleton at ell / omega^(N+1), equals eq. 15.
    config = small_config()
    ctrl = build_controller(config)
    ref, ad = config.reference, config.adaptation
    rng = np.random.default_rng(11)
    for _ in range(10):
        xbar = rng.uniform(-2, 2, 4)
        qm, qdm = rng.uniform(-2, 2, 2), rng.uniform(-2, 2, 2)
        theta = random_theta(rng, config, ctrl.rules)
        vartheta = rng.uniform(-5, 5, 2)
        t = rng.uniform(0, 10)
        tau = np.asarray(ctrl.control(xbar, qm, qdm, theta, vartheta, t)).ravel()
        mu = numpy_firing(xbar, config.labels, range(4))
        phi = np.sum(np.sqrt(mu * (1 - mu)))
        for i in range(2):
            block = theta[i * ctrl.n_theta : (i + 1) * ctrl.n_theta]
            beta, omega = block[: ctrl.rules], block[ctrl.rules :]
            e = np.array([xbar[i] - qm[i], xbar[2 + i] - qdm[i]])
            s = (ctrl.P[i] @ e)[1]
            a_lr = np.tanh(s * phi / ad.eps) * vartheta[i]
            v = ref.amplitude[i] * np.sin(ref.frequency[i] * t + ref.phase[i])
            ell = ref.l1[i] * xbar[i] + ref.l2[i] * xbar[2 + i] + v
            a_right = abs(a_lr) + 1.0
            a_left = a_right + 2 * a_lr  # a_LR = (a_left - a_right) / 2
            centres = -beta / omega[: ctrl.rules]
            centroids = alpha_cut_centroid(centres, a_left, a_right, omega[: ctrl.rules], mu)
            centroids = np.append(centroids, ell / omega[-1])  # rule N+1: mu = 1, no spread
            expected = centre_average(omega, np.append(mu, 1.0), centroids)
            assert tau[i] == pytest.approx(expected, rel=1e-9, abs=1e-9)


def test_per_joint_control_reads_only_its_own_joint():
    config = small_config(rule_base="per-joint")
    ctrl = build_controller(config)
    rng = np.random.default_rng(12)
    theta = random_theta(rng, config, ctrl.rules)
    args = [np.zeros(2), np.zeros(2), theta, np.ones(2), 0.3]
    tau_a = np.asarray(ctrl.control(np.array([0.1, 0.2, 0.3, 0.4]), *args)).ravel()
    tau_b = np.asarray(ctrl.control(np.array([0.1, 1.2, 0.3, -0.4]), *args)).ravel()
    # joint 2's inputs changed: joint 1's fhat, ghat, phi and s are unchanged
    assert tau_a[0] == tau_b[0]
    assert tau_a[1] != tau_b[1]
    mu, phi = ctrl.firing(np.array([0.1, 1.2, 0.3, -0.4]))
    np.testing.assert_allclose(
        np.asarray(mu)[:, 1],
        numpy_firing([0.1, 1.2, 0.3, -0.4], config.labels, (1, 3)),
        rtol=1e-12,
    )


def test_ghat_is_omega_dot_mu_prime():
    config = small_config()
    ctrl = build_controller(config)
    rng = np.random.default_rng(13)
    xbar = rng.uniform(-1, 1, 4)
    theta = random_theta(rng, config, ctrl.rules)
    mu = numpy_firing(xbar, config.labels, range(4))
    ghat = np.asarray(ctrl.ghat(xbar, theta)).ravel()
    for i in range(2):
        omega = theta[i * ctrl.n_theta + ctrl.rules : (i + 1) * ctrl.n_theta]
        assert ghat[i] == pytest.approx(omega @ np.append(mu, 1.0), rel=1e-12)


# --- adaptation ----------------------------------------------------------------------------


def _adaptation_point(rng, ctrl, s_target):
    """xbar, qM, qdM with s_i = b^T P_i e_i = s_target_i (position error 0)."""
    qm = rng.uniform(-1, 1, 2)
    qdm = rng.uniform(-1, 1, 2)
    e_vel = np.asarray(s_target) / ctrl.P[:, 1, 1]
    return np.concatenate([qm, qdm + e_vel]), qm, qdm


def test_dead_zone_derivatives_are_exactly_zero_inside():
    config = small_config()
    ctrl = build_controller(config)
    d0 = np.array(config.adaptation.d0)
    rng = np.random.default_rng(14)
    theta = random_theta(rng, config, ctrl.rules)
    theta0 = random_theta(rng, config, ctrl.rules)
    vartheta = np.array([3.0, -4.0])
    for scale in (0.0, 0.3, 0.99, -0.7):
        xbar, qm, qdm = _adaptation_point(rng, ctrl, scale * d0)
        out = ctrl.adaptation(xbar, qm, qdm, theta, vartheta, 0.2, [50.0, -30.0], theta0)
        assert np.all(np.asarray(out[0]) == 0.0)
        assert np.all(np.asarray(out[1]) == 0.0)
    # outside the dead zone (joint 1 only): joint 1 adapts, joint 2 stays frozen
    xbar, qm, qdm = _adaptation_point(rng, ctrl, [1.5 * d0[0], 0.5 * d0[1]])
    theta_dot, vartheta_dot = (
        np.asarray(v).ravel()
        for v in ctrl.adaptation(xbar, qm, qdm, theta, vartheta, 0.2, [50.0, -30.0], theta0)
    )
    assert np.all(theta_dot[: ctrl.n_theta] != 0) and vartheta_dot[0] != 0
    assert np.all(theta_dot[ctrl.n_theta :] == 0) and vartheta_dot[1] == 0


def test_adaptation_law_matches_spec_formula_inside_the_box():
    # raw_theta_i = R_i^-1 (w_i s_i - sigma1 (theta_i - theta0_i)), w_i = [mu; mu' tau_i];
    # raw_vartheta_i = (phi varphi_i s_i - sigma2 (vartheta_i - vartheta0_i)) / r_vartheta_i
    config = small_config(adaptation=replace(Adaptation(), d0=(0.0, 0.0)))
    ctrl = build_controller(config)
    ad = config.adaptation
    rng = np.random.default_rng(15)
    theta = random_theta(rng, config, ctrl.rules)
    theta0 = random_theta(rng, config, ctrl.rules)
    vartheta, tau = np.array([3.0, -4.0]), np.array([20.0, -7.0])
    xbar, qm, qdm = _adaptation_point(rng, ctrl, [0.4, -0.8])
    theta_dot, vartheta_dot = (
        np.asarray(v).ravel()
        for v in ctrl.adaptation(xbar, qm, qdm, theta, vartheta, 0.0, tau, theta0)
    )
    mu = numpy_firing(xbar, config.labels, range(4))
    phi = np.sum(np.sqrt(mu * (1 - mu)))
    for i, s in enumerate((0.4, -0.8)):
        block = slice(i * ctrl.n_theta, (i + 1) * ctrl.n_theta)
        w = np.concatenate([mu, np.append(mu, 1.0) * tau[i]])
        r = np.concatenate(
            [np.full(ctrl.rules, ad.r_beta[i]), np.full(ctrl.rules + 1, ad.r_omega[i])]
        )
        expected = (w * s - ad.sigma1 * (theta[block] - theta0[block])) / r
        np.testing.assert_allclose(theta_dot[block], expected, rtol=1e-10, atol=1e-15)
        varphi = np.tanh(s * phi / ad.eps)
        expected_v = (phi * varphi * s - ad.sigma2 * (vartheta[i] - ad.vartheta0[i])) / (
            ad.r_vartheta[i]
        )
        assert vartheta_dot[i] == pytest.approx(expected_v, rel=1e-10)


def test_vartheta_leak_acts_inside_the_dead_zone_by_its_closed_form():
    # inside the dead zone the paper's law freezes vartheta; the leak (not the paper's)
    # relaxes it at - leak (vartheta_i - vartheta0_i) / r_vartheta_i, theta still frozen
    leak = 0.05
    ad = replace(Adaptation(), vartheta_leak=leak, r_vartheta=(1.0, 2.5))
    config = small_config(adaptation=ad)
    ctrl = build_controller(config)
    rng = np.random.default_rng(16)
    theta = random_theta(rng, config, ctrl.rules)
    theta0 = random_theta(rng, config, ctrl.rules)
    vartheta = np.array([11.0, 14.0])
    xbar, qm, qdm = _adaptation_point(rng, ctrl, 0.5 * np.array(ad.d0))
    theta_dot, vartheta_dot = (
        np.asarray(v).ravel()
        for v in ctrl.adaptation(xbar, qm, qdm, theta, vartheta, 0.2, [50.0, -30.0], theta0)
    )
    assert np.all(theta_dot == 0.0)
    expected = -leak * (vartheta - np.array(ad.vartheta0)) / np.array(ad.r_vartheta)
    np.testing.assert_allclose(vartheta_dot, expected, rtol=1e-14)
    # outside the dead zone it adds to the paper's rate (spec Section 4's formula)
    plain = build_controller(small_config(adaptation=replace(ad, vartheta_leak=0.0)))
    xbar, qm, qdm = _adaptation_point(rng, ctrl, [1.5 * ad.d0[0], -1.5 * ad.d0[1]])
    with_leak = np.asarray(ctrl.adaptation(xbar, qm, qdm, theta, vartheta, 0.2, [5.0, 3.0],
                                           theta0)[1]).ravel()
    paper = np.asarray(plain.adaptation(xbar, qm, qdm, theta, vartheta, 0.2, [5.0, 3.0],
                                        theta0)[1]).ravel()
    np.testing.assert_allclose(with_leak - paper, expected, rtol=1e-9, atol=1e-12)


def test_projection_scales_outward_derivatives_only():
    value = ca.DM([0.5, 1.0, 1.0 + 0.0025, 1.0 + 0.0025, 1.0 + 0.005, 1.2, -0.0025, -0.01])
    raw = ca.DM([3.0, 3.0, 3.0, -3.0, 3.0, 3.0, -3.0, 2.0])
    out = np.asarray(projection(value, raw, 0.0, 1.0, 0.005)).ravel()
    # inside or on the bound: unchanged; past it by half eps_theta: halved if outward;
    # past by eps_theta or more: 0 if outward; inward derivatives unchanged
    np.testing.assert_allclose(out, [3.0, 3.0, 1.5, -3.0, 0.0, 0.0, -1.5, 2.0], atol=1e-12)


def _pushing_config(**changes):
    """Fast adaptation (small R, no sigma) that pushes parameters out of a tight box,
    still resolved by RK4 at 1 ms near the bounds (rate / eps_theta << 1 / step)."""
    ad = replace(
        Adaptation(),
        sigma1=0.0,
        sigma2=0.0,
        d0=(0.0, 0.0),
        r_beta=(0.5, 0.5),
        r_omega=(50.0, 50.0),
        r_vartheta=(0.5, 0.5),
        beta_max=(5.0, 5.0),
        omega_min=(0.02, 0.02),
        omega_max=(0.1, 0.4),
        vartheta0=(1.0, 1.0),
        vartheta_max=(2.0, 2.0),
        **changes,
    )
    return small_config(rule_base="per-joint", adaptation=ad)


def _theta_at_bounds(config, rules, rng, beyond=0.0):
    ad = config.adaptation
    parts = []
    for i in range(config.n):
        parts.append(rng.choice([-1.0, 1.0], rules) * (ad.beta_max[i] + beyond))
        parts.append(np.full(rules + 1, ad.omega_max[i] + beyond))
    return np.concatenate(parts)


def test_projection_keeps_parameters_within_eps_theta_and_ghat_positive(paper_dynamics):
    config = _pushing_config()
    cl = build_closed_loop(config, paper_dynamics)
    eps_theta = config.adaptation.eps_theta
    rng = np.random.default_rng(16)
    theta0 = _theta_at_bounds(config, cl.controller.rules, rng)
    x0 = initial_state(cl, theta0, np.array([2.0, 2.0]))  # vartheta at its bound too
    traj = simulate(cl, x0, 1.0, 1e-3, progress=False)
    # pushed past the box (the projection acted), never further than eps_theta
    assert 0.5 * eps_theta < traj.box_violation_max <= eps_theta * (1 + 1e-9)
    assert np.all(traj.ghat > 0)
    bv = np.asarray(cl.box_violation(traj.x_final)).item()
    assert bv <= eps_theta * (1 + 1e-9)


def test_parameters_started_beyond_the_box_do_not_move_further_out(paper_dynamics):
    config = _pushing_config()
    cl = build_closed_loop(config, paper_dynamics)
    eps_theta = config.adaptation.eps_theta
    rng = np.random.default_rng(17)
    for beyond in (0.5 * eps_theta, 3 * eps_theta):
        theta0 = _theta_at_bounds(config, cl.controller.rules, rng, beyond=beyond)
        x0 = initial_state(cl, theta0, np.array([2.0, 2.0]))
        traj = simulate(cl, x0, 0.5, 1e-3, progress=False)
        assert traj.box_violation_max <= max(beyond, eps_theta) * (1 + 1e-9)
        assert np.all(traj.ghat > 0)


# --- Lyapunov check of the adaptation's signs -------------------------------------------


def _fuzzy_plant(config, beta_star, omega_star):
    """Decoupled qdd_i = beta*_i . mu(x) + (omega*_i . mu'(x)) tau_i, mu by explicit products
    (independent of fuzzy.py), so f and g are exactly representable (zeta = 0)."""
    labels = config.labels
    x = ca.SX.sym("x", 4)
    memberships = [
        ca.exp(-((x[k] - ca.DM(labels[k].centres)) ** 2) / ca.DM(labels[k].widths))
        for k in range(4)
    ]
    products = []
    for picks in itertools.product(*[range(lab.count) for lab in labels]):
        term = 1
        for k, label in enumerate(picks):
            term = term * memberships[k][label]
        products.append(term)
    mu = ca.vertcat(*products)
    f = ca.vertcat(*[ca.dot(ca.DM(beta_star[i]), mu) for i in range(2)])
    g = ca.vertcat(*[ca.dot(ca.DM(omega_star[i]), ca.vertcat(mu, 1)) for i in range(2)])
    fg = ca.Function("fg", [x], [f, g])

    def plant(q, qd, tau, t):
        f_val, g_val = fg(ca.vertcat(q, qd))
        return f_val + g_val * tau

    return plant


@pytest.fixture(scope="module")
def lyapunov_setup():
    ad = replace(
        Adaptation(),
        sigma1=0.0,
        sigma2=0.0,
        d0=(0.0, 0.0),
        eps=0.5,
        r_beta=(0.5, 0.5),
        r_omega=(5.0, 5.0),
        r_vartheta=(1.0, 2.0),
        beta_max=(50.0, 50.0),
        omega_min=(0.05, 0.05),
        omega_max=(5.0, 5.0),
        vartheta0=(0.0, 0.0),
        vartheta_max=(100.0, 100.0),
    )
    config = small_config(
        adaptation=ad,
        disturbance=replace(Disturbance(), enabled=False),
        noise=replace(Noise(), enabled=False),
    )
    n_rules = 81
    rng = np.random.default_rng(18)
    beta_star = rng.uniform(-5, 5, (2, n_rules))
    omega_star = rng.uniform(0.3, 1.0, (2, n_rules + 1))
    cl = build_closed_loop(config, _fuzzy_plant(config, beta_star, omega_star))
    theta_star = np.concatenate([np.concatenate([beta_star[i], omega_star[i]]) for i in range(2)])
    r_diag = np.concatenate(
        [
            np.concatenate([np.full(n_rules, ad.r_beta[i]), np.full(n_rules + 1, ad.r_omega[i])])
            for i in range(2)
        ]
    )
    theta0 = random_theta(rng, config, n_rules) * np.tile(
        np.concatenate([np.full(n_rules, 10.0), np.ones(n_rules + 1)]), 2
    )
    x0 = initial_state(cl, theta0, np.zeros(2), q0=np.array([-1.2, -1.0]))
    return cl, theta_star, r_diag, x0


def _errors(x):
    return [np.array([x[i] - x[4 + i], x[2 + i] - x[6 + i]]) for i in range(2)]


def _lyapunov_value(cl, theta_star, r_diag, x):
    """V = sum_i (e_i' P_i e_i + theta~_i' R_i theta~_i + r_vartheta_i vartheta_i^2) / 2."""
    p = cl.controller.P
    r_v = np.array(cl.controller.config.adaptation.r_vartheta)
    tilde = x[cl.theta] - theta_star
    v = sum(e @ p[i] @ e for i, e in enumerate(_errors(x)))
    return (v + tilde @ (r_diag * tilde) + r_v @ x[cl.vartheta] ** 2) / 2


def test_lyapunov_derivative_equals_minus_half_eQe_pointwise(lyapunov_setup):
    cl, theta_star, r_diag, x0 = lyapunov_setup
    p = cl.controller.P
    q_w = cl.controller.config.adaptation.q_weight
    r_v = np.array(cl.controller.config.adaptation.r_vartheta)
    rng = np.random.default_rng(19)
    for _ in range(5):
        x = x0.copy()
        x[:8] += rng.uniform(-0.5, 0.5, 8)
        x[cl.theta] = theta_star + rng.uniform(-0.05, 0.05, cl.n_p) * np.abs(theta_star)
        x[cl.vartheta] = rng.uniform(-3, 3, 2)
        xdot = np.asarray(cl.rhs(x, rng.uniform(0, 5), np.zeros(4), x0[cl.theta])).ravel()
        errors, rates = _errors(x), _errors(xdot)
        dv = sum(e @ p[i] @ r for i, (e, r) in enumerate(zip(errors, rates, strict=True)))
        dv += (x[cl.theta] - theta_star) @ (r_diag * xdot[cl.theta])
        dv += r_v @ (x[cl.vartheta] * xdot[cl.vartheta])
        expected = -sum(q_w[i] * e @ e for i, e in enumerate(errors)) / 2
        assert dv == pytest.approx(expected, rel=1e-9, abs=1e-9)


def test_lyapunov_function_decreases_along_the_simulated_loop(lyapunov_setup):
    cl, theta_star, r_diag, x0 = lyapunov_setup
    q_w = cl.controller.config.adaptation.q_weight
    segment, step = 0.05, 2.5e-4
    x, values, integral = x0, [_lyapunov_value(cl, theta_star, r_diag, x0)], [0.0]
    for k in range(16):
        traj = simulate(cl, x, segment, step, t0=k * segment, progress=False)
        assert traj.box_violation_max == 0.0  # projection never active: dV = -e'Qe/2
        e_q = sum(
            q_w[i] * ((traj.q - traj.qM)[:, i] ** 2 + (traj.qd - traj.qdM)[:, i] ** 2)
            for i in range(2)
        )
        integral.append(integral[-1] - np.trapezoid(e_q / 2, traj.t))
        x = traj.x_final
        values.append(_lyapunov_value(cl, theta_star, r_diag, x))
    values, integral = np.array(values), np.array(integral)
    assert np.all(np.diff(values) <= 1e-9 * values[0])
    drop = values - values[0]
    assert drop[-1] < -0.1  # the error did something
    np.testing.assert_allclose(drop, integral, rtol=1e-5, atol=1e-6)


# --- closed loop ---------------------------------------------------------------------------


def test_paper_closed_loop_dimensions(paper_dynamics):
    cl = build_closed_loop(paper_config(), paper_dynamics)
    assert cl.n_x == 2512 and cl.controller.rules == 625 and cl.n_p == 2502
    assert (cl.theta.start, cl.theta.stop, cl.vartheta.stop) == (8, 2510, 2512)


def test_closed_loop_rhs_assembles_plant_disturbance_noise_and_reference(paper_dynamics):
    config = small_config()
    cl = build_closed_loop(config, paper_dynamics)
    ctrl = cl.controller
    rng = np.random.default_rng(20)
    theta0 = random_theta(rng, config, ctrl.rules)
    x = initial_state(cl, random_theta(rng, config, ctrl.rules), np.array([1.0, 2.0]))
    x[:8] = rng.uniform(-1, 1, 8)
    t, noise = 0.7, rng.uniform(-0.05, 0.05, 4)
    xdot = np.asarray(cl.rhs(x, t, noise, theta0)).ravel()
    q, qd, qm, qdm = x[0:2], x[2:4], x[4:6], x[6:8]
    theta, vartheta = x[cl.theta], x[cl.vartheta]
    xbar = np.concatenate([q, qd]) + noise
    tau = np.asarray(ctrl.control(xbar, qm, qdm, theta, vartheta, t)).ravel()
    dist = config.disturbance
    delta = np.array(dist.velocity_gain) @ np.sin(qd) + np.array(dist.time_amplitude) * np.sin(t)
    qdd = paper_dynamics.forward_dynamics(q, qd, tau + delta)
    ref = config.reference
    v = np.array(ref.amplitude) * np.sin(np.array(ref.frequency) * t + np.array(ref.phase))
    qddm = np.array(ref.l1) * qm + np.array(ref.l2) * qdm + v
    theta_dot, vartheta_dot = ctrl.adaptation(xbar, qm, qdm, theta, vartheta, t, tau, theta0)
    np.testing.assert_allclose(xdot[0:2], qd)
    np.testing.assert_allclose(xdot[2:4], _flat(qdd), rtol=1e-10)
    np.testing.assert_allclose(xdot[4:6], qdm)
    np.testing.assert_allclose(xdot[6:8], qddm, rtol=1e-12)
    np.testing.assert_allclose(xdot[cl.theta], _flat(theta_dot), rtol=1e-12)
    np.testing.assert_allclose(xdot[cl.vartheta], _flat(vartheta_dot), rtol=1e-12)
    y = np.asarray(cl.outputs(x, t, noise, theta0)).ravel()
    np.testing.assert_allclose(y[:2], tau, rtol=1e-12)
    np.testing.assert_allclose(y[2:4], _flat(ctrl.ghat(xbar, theta)), rtol=1e-12)


def test_box_violation_is_largest_distance_outside_the_box(paper_dynamics):
    config = small_config()
    cl = build_closed_loop(config, paper_dynamics)
    ad = config.adaptation
    rng = np.random.default_rng(21)
    x = initial_state(cl, random_theta(rng, config, cl.controller.rules))
    assert np.asarray(cl.box_violation(x)).item() == 0.0
    x[cl.theta.start + 3] = ad.beta_max[0] + 0.25  # a beta of joint 1
    x[cl.theta.start + cl.controller.rules + 1] = ad.omega_min[0] - 0.005  # an omega
    x[cl.vartheta.start + 1] = -ad.vartheta_max[1] - 0.1
    assert np.asarray(cl.box_violation(x)).item() == pytest.approx(0.25)


def test_generated_c_is_small_and_independent_of_rule_count(paper_dynamics, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    sizes = {}
    for name, config in (("k5", paper_config()), ("k3", small_config())):
        cl = build_closed_loop(config, paper_dynamics)
        cl.rhs.generate(f"rhs_{name}.c")
        sizes[name] = Path(f"rhs_{name}.c").stat().st_size
    assert sizes["k5"] < 50_000  # N = 625
    assert abs(sizes["k5"] - sizes["k3"]) < 0.1 * sizes["k3"]  # N = 81: same loops


# --- configuration -------------------------------------------------------------------------


def test_paper_config_is_valid():
    assert validate_config(paper_config()) == paper_config()


@pytest.mark.parametrize(
    ("changes", "field"),
    [
        ({"rule_base": "full"}, "rule_base"),
        ({"labels": (Labels(),) * 3}, "labels has 3 entries"),
        ({"labels": (Labels(widths=(0.25, 0.25, 0.0, 0.25, 0.25)),) * 4}, "labels[0].widths[2]"),
        ({"labels": (Labels(widths=(0.25,)),) * 4}, "labels[0].widths has 1 entries"),
        ({"reference": replace(paper_config().reference, l1=(-1.0, 4.0))}, "reference.l1[1]"),
        ({"reference": replace(paper_config().reference, l2=(0.0, -2.0))}, "reference.l2[0]"),
        ({"reference": replace(paper_config().reference, q0=(1.0,))}, "reference.q0"),
        ({"adaptation": replace(Adaptation(), eps=0.0)}, "adaptation.eps"),
        ({"adaptation": replace(Adaptation(), eps_theta=-1.0)}, "adaptation.eps_theta"),
        ({"adaptation": replace(Adaptation(), omega_min=(0.01, 0.004))}, "adaptation.omega_min[1]"),
        ({"adaptation": replace(Adaptation(), omega_max=(0.1, 0.01))}, "adaptation.omega_max[1]"),
        ({"adaptation": replace(Adaptation(), d0=(1.0,))}, "adaptation.d0 has 1 entries"),
        ({"adaptation": replace(Adaptation(), r_omega=(0.0, 1.0))}, "adaptation.r_omega[0]"),
        ({"adaptation": replace(Adaptation(), sigma1=-0.1)}, "adaptation.sigma1"),
        ({"adaptation": replace(Adaptation(), vartheta_leak=-0.1)}, "adaptation.vartheta_leak"),
        ({"adaptation": replace(Adaptation(), vartheta_leak=float("nan"))},
         "adaptation.vartheta_leak"),
        ({"adaptation": replace(Adaptation(), vartheta0=(40.0, 20.0))}, "adaptation.vartheta0[0]"),
        (
            {"disturbance": replace(Disturbance(), velocity_gain=((1.0,), (1.0, 2.0)))},
            "disturbance.velocity_gain[0]",
        ),
        ({"noise": replace(Noise(), period=0.0)}, "noise.period"),
        ({"noise": replace(Noise(), low=0.1, high=0.0)}, "noise.high"),
    ],
)
def test_validate_config_names_the_field(changes, field):
    with pytest.raises(ConfigError) as info:
        validate_config(replace(paper_config(), **changes))
    assert field in str(info.value)


def test_build_controller_rejects_invalid_config():
    with pytest.raises(ConfigError, match="adaptation.eps"):
        build_controller(replace(paper_config(), adaptation=replace(Adaptation(), eps=-1.0)))


def test_closed_loop_rejects_a_plant_of_another_size():
    q, qd, tau = ca.SX.sym("q", 3), ca.SX.sym("qd", 3), ca.SX.sym("tau", 3)
    three_links = ca.Function("forward", [q, qd, tau], [tau - q - qd])
    with pytest.raises(ValueError, match="plant has 3 joints"):
        build_closed_loop(paper_config(), three_links)


@pytest.mark.parametrize("base", ["grid", "per-joint"])
def test_rhs_and_outputs_equal_the_independent_numpy_loop(paper_dynamics, base):
    # reference_numpy.py is a separate plain-NumPy implementation of spec Sections 1-4;
    # states include parameters outside the box (projection active) and noise.
    from rmfc_codegen import reference_numpy

    config = paper_config(rule_base=base)
    cl = build_closed_loop(config, paper_dynamics)
    rules = cl.controller.rules
    rng = np.random.default_rng(22)

    def theta():
        return np.concatenate(
            [np.concatenate([rng.uniform(-10, 10, rules), rng.uniform(0, 0.45, rules + 1)])] * 2
        )

    theta0 = theta()
    reference = reference_numpy.make_closed_loop(config, paper_dynamics, theta0)
    for _ in range(3):
        x = initial_state(cl, theta(), rng.uniform(-40, 40, 2))
        x[:8] += rng.uniform(-1, 1, 8)
        noise, t = rng.uniform(-0.05, 0.05, 4), rng.uniform(0, 10)
        expected = reference_numpy.rhs(reference, x, t, noise)
        np.testing.assert_allclose(
            _flat(cl.rhs(x, t, noise, theta0)), expected, rtol=1e-12, atol=1e-12
        )
        np.testing.assert_allclose(
            _flat(cl.outputs(x, t, noise, theta0)),
            reference_numpy.outputs(reference, x, t, noise),
            rtol=1e-12,
            atol=1e-12,
        )


def _config_for(n, rule_base):
    return replace(
        paper_config(),
        n=n,
        rule_base=rule_base,
        labels=(LABELS3,) * (2 * n),
        reference=replace(
            paper_config().reference,
            l1=(-1.0,) * n,
            l2=(-2.0,) * n,
            amplitude=(1.0,) * n,
            frequency=(1.0,) * n,
            phase=(0.0,) * n,
            q0=(0.1,) * n,
            qd0=(0.0,) * n,
        ),
        adaptation=replace(
            Adaptation(),
            q_weight=(10.0,) * n,
            r_beta=(0.1,) * n,
            r_omega=(100.0,) * n,
            r_vartheta=(1.0,) * n,
            d0=(0.01,) * n,
            beta_max=(100.0,) * n,
            omega_min=(0.01,) * n,
            omega_max=(1.0,) * n,
            vartheta0=(1.0,) * n,
            vartheta_max=(4.0,) * n,
        ),
        disturbance=replace(
            Disturbance(),
            velocity_gain=tuple(tuple(0.1 * (i == j) for j in range(n)) for i in range(n)),
            time_amplitude=(0.1,) * n,
        ),
    )


@pytest.mark.parametrize(("n", "base"), [(1, "grid"), (3, "per-joint"), (3, "grid")])
def test_other_joint_counts_match_the_numpy_loop(n, base):
    from rmfc_codegen import reference_numpy

    config = _config_for(n, base)

    def plant(q, qd, tau, t=None):  # decoupled spring-damper joints, CasADi or NumPy
        return -2.0 * q - qd + 0.5 * tau

    cl = build_closed_loop(config, plant)
    rules = cl.controller.rules
    assert rules == (3 ** (2 * n) if base == "grid" else 9)
    assert cl.n_x == 4 * n + n * (2 * rules + 1) + n
    rng = np.random.default_rng(23)
    theta0 = np.concatenate(
        [np.concatenate([rng.uniform(-1, 1, rules), rng.uniform(0.2, 0.8, rules + 1)])] * n
    )
    reference = reference_numpy.make_closed_loop(
        config, lambda q, qd, tau: plant(q, qd, tau), theta0
    )
    x = initial_state(cl, theta0)
    x[: 4 * n] += rng.uniform(-0.5, 0.5, 4 * n)
    noise = rng.uniform(-0.05, 0.05, 2 * n)
    np.testing.assert_allclose(
        _flat(cl.rhs(x, 0.4, noise, theta0)),
        reference_numpy.rhs(reference, x, 0.4, noise),
        rtol=1e-12,
        atol=1e-12,
    )
    traj = simulate(cl, x, 0.02, 1e-3, progress=False)
    assert traj.q.shape == (21, n) and np.all(np.isfinite(traj.x_final))


@pytest.mark.parametrize("base", ["grid", "per-joint"])
def test_codegen_formulation_equals_the_vm_one_bit_for_bit(paper_dynamics, base):
    """rhs_codegen / outputs_codegen (fused rule sums, for generated C) give the same bits as
    rhs / outputs, inside and outside the dead zone, with theta past its box and noise."""
    cl = build_closed_loop(paper_config(rule_base=base), paper_dynamics)
    rng = np.random.default_rng(3)
    m = 40
    x = np.zeros((cl.n_x, m))
    x[:8] = rng.standard_normal((8, m)) * np.repeat([0.0, 0.01, 0.3, 1.0], m // 4)
    x[cl.theta] = rng.uniform(-2.0, 2.0, (cl.n_p, m))
    x[cl.vartheta] = rng.uniform(0.0, 40.0, (2, m))
    t = rng.uniform(0.0, 5.0, (1, m))
    noise = 1e-3 * rng.standard_normal((4, m))
    p = rng.uniform(-1.0, 1.0, (cl.n_p, m))
    args = (x, t, noise, p)
    for vm, c in ((cl.rhs, cl.rhs_codegen), (cl.outputs, cl.outputs_codegen)):
        a, b = np.asarray(vm.map(m)(*args)), np.asarray(c.map(m)(*args))
        assert np.array_equal(a.view(np.uint64), b.view(np.uint64))
    xdot = np.asarray(cl.rhs.map(m)(*args))[cl.theta]
    assert np.all(xdot[:, :8] == 0) and np.any(xdot != 0)  # both sides of the dead zone
