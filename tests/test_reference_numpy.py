"""The independent NumPy closed loop: against the CasADi build, and properties of its own."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

import derive
from rmfc_codegen import build
from rmfc_codegen import initialise as ini
from rmfc_codegen import reference_numpy as rn
from rmfc_codegen.config import paper_config

CFG = paper_config()
ARM = rn.TwoLinkArm.paper()
N = 625
THETA0 = ini.random_theta0(CFG, 0)


@pytest.fixture(scope="module")
def numpy_loop():
    return rn.make_closed_loop(CFG, ARM, THETA0)


def random_states(cl, rng, count):
    """States all over: tracking errors large and small, theta partly outside its box."""
    base = cl.initial_state(THETA0)
    out = []
    for k in range(count):
        x = base.copy()
        scale = 0.5 if k % 2 else 0.02  # odd: dead zone open; even: mostly inside it
        x[:8] = rng.normal(0, 1, 8)
        x[4:8] = x[:4] + rng.normal(0, scale, 4)  # qM, qdM near q, qd
        x[8:-2] += np.where(rng.random(2 * (2 * N + 1)) < 0.2, rng.normal(0, 1, 2502), 0.0)
        x[-2:] = rng.normal(0, 30, 2)
        out.append(x)
    return out


def test_rhs_and_outputs_match_casadi_build(numpy_loop):
    plant = derive.derive_dynamics(derive.paper_arm())
    cl = build.build_closed_loop(CFG, plant)
    assert cl.n_x == numpy_loop.n_x
    rng = np.random.default_rng(42)
    active = 0
    for x in random_states(numpy_loop, rng, 16):
        t = rng.uniform(0, 20)
        noise = rng.uniform(-0.056, 0.05, 4)
        anchor = THETA0 if active % 2 else ini.random_theta0(CFG, 9)  # the p input, theta0
        a = np.asarray(cl.rhs(x, t, noise, anchor)).ravel()
        b = rn.rhs(numpy_loop, x, t, noise, theta0=anchor)
        assert np.allclose(a, b, rtol=0, atol=1e-12 * max(1.0, np.abs(b).max()))
        ya = np.asarray(cl.outputs(x, t, noise, THETA0)).ravel()
        yb = rn.outputs(numpy_loop, x, t, noise)
        assert np.allclose(ya, yb, rtol=0, atol=1e-12 * max(1.0, np.abs(yb).max()))
        active += int(np.any(b[8:] != 0))
    assert 0 < active < 16  # both sides of the dead zone were compared


def test_textbook_arm_matches_derived_model():
    dyn = derive.derive_dynamics(derive.paper_arm())
    rng = np.random.default_rng(0)
    for _ in range(5):
        q, qd, tau = rng.normal(0, 2, 2), rng.normal(0, 2, 2), rng.normal(0, 100, 2)
        assert np.allclose(dyn.forward_dynamics(q, qd, tau), ARM.forward_dynamics(q, qd, tau))


def test_lyapunov_p_solves_the_lyapunov_equation():
    for l1, l2, qw in ((-1.0, -1.0, 10.0), (-4.0, -2.0, 10.0), (-0.3, -5.0, 2.0)):
        a = np.array([[0.0, 1.0], [l1, l2]])
        p = rn.lyapunov_p(l1, l2, qw)
        assert np.allclose(a.T @ p + p @ a, -qw * np.eye(2), atol=1e-12)
        assert np.all(np.linalg.eigvalsh(p) > 0)


def test_grid_firing_is_the_kronecker_product_first_input_slowest(numpy_loop):
    xbar = np.array([0.3, -1.1, 0.7, 2.0])
    mu, phi = rn.firing(numpy_loop, xbar)
    c = np.asarray(CFG.labels[0].centres)
    a = [np.exp(-((x - c) ** 2) / 0.25) for x in xbar]
    for idx in [(0, 0, 0, 0), (1, 2, 3, 4), (4, 0, 2, 1)]:
        j = ((idx[0] * 5 + idx[1]) * 5 + idx[2]) * 5 + idx[3]
        assert mu[j, 0] == pytest.approx(np.prod([a[k][idx[k]] for k in range(4)]), rel=1e-14)
    assert np.allclose(mu[:, 0], mu[:, 1])
    assert mu[:, 0].sum() == pytest.approx(np.prod([v.sum() for v in a]), rel=1e-13)
    assert phi[0] == pytest.approx(np.sum(mu[:, 0] * np.sqrt(1 / mu[:, 0] - 1)), rel=1e-12)


def test_per_joint_rule_base_reads_own_inputs_only():
    cfg = replace(CFG, rule_base="per-joint")
    theta0 = ini.random_theta0(cfg, 1)
    cl = rn.make_closed_loop(cfg, ARM, theta0)
    assert cl.rules == 25 and cl.n_x == 8 + 2 * 51 + 2
    x1 = np.array([0.3, -1.1, 0.7, 2.0])
    x2 = x1.copy()
    x2[[1, 3]] += 0.4  # joint 2's inputs
    mu1, _ = rn.firing(cl, x1)
    mu2, _ = rn.firing(cl, x2)
    assert np.array_equal(mu1[:, 0], mu2[:, 0]) and not np.allclose(mu1[:, 1], mu2[:, 1])


def test_control_is_eq15(numpy_loop):
    rng = np.random.default_rng(3)
    x = random_states(numpy_loop, rng, 2)[1]
    t, noise = 1.7, np.array([0.01, -0.02, 0.03, 0.0])
    y = rn.outputs(numpy_loop, x, t, noise)
    tau, ghat = y[:2], y[2:4]
    xbar = x[:4] + noise
    mu, phi = rn.firing(numpy_loop, xbar)
    theta = x[8:-2].reshape(2, 2 * N + 1)
    ell = rn.synthesis_input(numpy_loop, xbar, t)
    for i in range(2):
        e = np.array([xbar[i] - x[4 + i], xbar[2 + i] - x[6 + i]])
        s = numpy_loop.pb[i] @ e
        fhat = theta[i, :N] @ mu[:, i]
        assert ghat[i] == pytest.approx(theta[i, N:] @ np.append(mu[:, i], 1.0), rel=1e-13)
        robust = np.tanh(s * phi[i] / CFG.adaptation.eps) * x[-2 + i] * phi[i]
        assert ghat[i] * tau[i] + fhat + robust == pytest.approx(ell[i], rel=1e-12, abs=1e-9)


def test_zero_error_state_inside_dead_zone_freezes_parameters(numpy_loop):
    x = numpy_loop.initial_state(THETA0)  # q = qM, qd = qdM: s = 0 <= d0
    xdot = rn.rhs(numpy_loop, x, 0.3)
    assert np.all(xdot[numpy_loop.theta] == 0) and np.all(xdot[numpy_loop.vartheta] == 0)
    assert np.array_equal(xdot[:2], x[2:4])  # qdot = qd


def test_projection_stops_outward_motion_past_eps_theta():
    eps = 0.005
    lo, hi = np.zeros(5), np.ones(5)
    value = np.array([1.0 + 2 * eps, 1.0 + eps / 2, -2 * eps, 0.5, 1.0 + 2 * eps])
    raw = np.array([1.0, 1.0, -1.0, 1.0, -1.0])
    out = rn.project(raw, value, lo, hi, eps)
    assert out[0] == 0.0 and out[2] == 0.0  # past the layer, pointing out: stopped
    assert out[1] == pytest.approx(0.5)  # halfway into the layer: halved
    assert out[3] == 1.0 and out[4] == -1.0  # inside, or pointing back in: untouched


def test_simulate_numpy_is_repeatable_and_keeps_box():
    cfg = replace(CFG, noise=replace(CFG.noise, enabled=True))
    cl = rn.make_closed_loop(cfg, ARM, THETA0)
    samples = np.random.default_rng(0).uniform(-0.056, 0.05, (200, 4))
    runs = [
        rn.simulate_numpy(cl, cl.initial_state(THETA0), 0.2, 5e-4, noise_samples=samples)
        for _ in range(2)
    ]
    assert runs[0].t.shape == (401,) and runs[0].q.shape == (401, 2)
    assert np.array_equal(runs[0].x_final, runs[1].x_final)
    assert runs[0].box_violation_max <= cfg.adaptation.eps_theta
    with pytest.raises(ValueError, match="noise.period"):
        rn.simulate_numpy(
            cl, cl.initial_state(THETA0), 0.2, 3e-4 * 2 / 3 * 2, noise_samples=samples
        )


def test_bad_theta0_is_named():
    with pytest.raises(ValueError, match="theta0"):
        rn.make_closed_loop(CFG, ARM, np.zeros(10))
