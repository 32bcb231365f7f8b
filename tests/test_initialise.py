"""theta0: random from a seed, and the nominal-model least squares (spec Section 6)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from rmfc_codegen import initialise as ini
from rmfc_codegen.config import paper_config
from rmfc_codegen.reference_numpy import TwoLinkArm

CFG = paper_config()
N = ini.rule_count(CFG)


def wide_box(beta_max: float = 1e4, omega_min: float = 1e-9, omega_max: float = 1e4):
    ad = replace(
        CFG.adaptation,
        beta_max=(beta_max,) * 2,
        omega_min=(omega_min,) * 2,
        omega_max=(omega_max,) * 2,
    )
    return replace(CFG, adaptation=ad)


def in_box(config, theta, tol=1e-12):
    lo, hi = ini.box_bounds(config)
    return bool(np.all(theta >= lo - tol) and np.all(theta <= hi + tol))


def representable_targets(config, points, seed=1):
    """f = beta* . mu, g = omega* . mu' with beta*, omega* well inside the box."""
    rng = np.random.default_rng(seed)
    mu = ini.firing_matrix(config, points)
    f = np.stack([mu[i] @ rng.uniform(-5, 5, N) for i in range(2)], axis=1)
    g = np.stack([mu[i] @ rng.uniform(0.02, 0.09, N) + 0.05 for i in range(2)], axis=1)
    return mu, f, g


def test_random_theta0_box_seed_and_shape():
    a, b, c = (ini.random_theta0(CFG, s) for s in (3, 3, 4))
    assert a.shape == (2 * (2 * N + 1),)
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    assert in_box(CFG, a)
    beta1 = a[:N]
    assert -10 <= beta1.min() < -9 and 9 < beta1.max() <= 10  # U(-10, 10), inside beta_max
    omega2 = a[2 * N + 1 + N :]
    assert omega2.max() == CFG.adaptation.omega_max[1]  # U(0, 2) clipped into the box


@pytest.mark.parametrize("seed", [-1, 1.5, True, "0"])
def test_random_theta0_rejects_bad_seed(seed):
    with pytest.raises(ValueError, match="seed"):
        ini.random_theta0(CFG, seed)


def test_training_points_on_and_near_reference():
    x = ini.training_points(CFG, seed=0)
    assert x.shape == (32, 4)
    assert np.array_equal(x, ini.training_points(CFG, seed=0))
    times = (np.arange(16) + 0.5) * ini.TRAINING_WINDOW / 16
    q, qd = ini.reference_trajectory(CFG, times)
    on = np.concatenate([q, qd], axis=1)
    assert np.allclose(x[0::2], on, atol=1e-12)  # even rows: on the trajectory
    off = x[1::2] - np.concatenate(ini.reference_trajectory(CFG, times + 0.3125), axis=1)
    assert 0 < np.abs(off).max() < 1.0  # odd rows: near it


def test_nominal_fit_paper_arm_in_box_and_close():
    theta, rep = ini.nominal_theta0(CFG, TwoLinkArm.paper(nominal=True), seed=0)
    assert rep.success and rep.status == "Solve_Succeeded" and rep.iterations > 0
    assert in_box(CFG, theta)
    x = ini.training_points(CFG, seed=0)
    f0, g0 = ini.nominal_targets(TwoLinkArm.paper(nominal=True), x)
    # f0 spans several rad/s^2 and g0 0.05..0.4 at these points; the fit is far closer
    assert max(rep.rms_f) < 0.05 * np.abs(f0).max()
    assert max(rep.rms_g) < 0.05 * np.abs(g0).max()


def test_exactly_representable_target_is_recovered():
    cfg = wide_box()
    x = ini.training_points(cfg, seed=2)
    mu, f, g = representable_targets(cfg, x)
    prior = np.concatenate([np.zeros(N), np.full(N + 1, 0.05)] * 2)
    theta, rep = ini.nominal_theta0(
        cfg, None, seed=2, points=x, targets=(f, g), regulariser=1e-10, prior=prior
    )
    assert rep.success
    th = theta.reshape(2, 2 * N + 1)
    for i in range(2):
        assert np.allclose(mu[i] @ th[i, :N], f[:, i], atol=1e-6 * np.abs(f).max())
        g_fit = mu[i] @ th[i, N : 2 * N] + th[i, 2 * N]
        assert np.allclose(g_fit, g[:, i], atol=1e-6 * np.abs(g).max())


def test_box_is_respected_when_active():
    # a target needing beta far beyond beta_max = 1: the fit stops at the box
    cfg = replace(CFG, adaptation=replace(CFG.adaptation, beta_max=(1.0, 1.0)))
    x = ini.training_points(cfg, seed=0)
    f = np.full((32, 2), 50.0)
    g = np.full((32, 2), 0.05)
    theta, rep = ini.nominal_theta0(cfg, None, points=x, targets=(f, g))
    assert rep.success and in_box(cfg, theta)
    assert np.isclose(np.abs(theta.reshape(2, -1)[:, :N]).max(), 1.0, atol=1e-6)


def ridge_solution(a, y, prior, lam):
    """argmin |a x - y|^2 + lam |x - prior|^2 by numpy lstsq (independent of the NLP)."""
    k, m = a.shape
    stacked = np.vstack([a, np.sqrt(lam) * np.eye(m)])
    rhs = np.concatenate([y, np.sqrt(lam) * prior])
    return np.linalg.lstsq(stacked, rhs, rcond=None)[0]


@pytest.mark.parametrize("lam", [1e-3, 1e-1])
def test_matches_independent_ridge_solve_when_box_inactive(lam):
    # the paper prior wants a negative always-firing credit: open the box on both sides
    cfg = wide_box(beta_max=1e3, omega_min=-1e3, omega_max=1e3)
    nominal = TwoLinkArm.paper(nominal=True)
    x = ini.training_points(cfg, seed=0)
    prior = ini.random_theta0(CFG, 5)  # a prior inside the paper box, so well inside this one
    theta, rep = ini.nominal_theta0(cfg, nominal, points=x, prior=prior, regulariser=lam)
    assert rep.success
    mu = ini.firing_matrix(cfg, x)
    f0, g0 = ini.nominal_targets(nominal, x)
    lo, hi = ini.box_bounds(cfg)
    expected = []
    for i in range(2):
        p = prior.reshape(2, -1)[i]
        expected.append(ridge_solution(mu[i], f0[:, i], p[:N], lam))
        a_g = np.concatenate([mu[i], np.ones((32, 1))], axis=1)
        expected.append(ridge_solution(a_g, g0[:, i], p[N:], lam))
    expected = np.concatenate(expected)
    assert np.all(expected > lo + 1e-6) and np.all(expected < hi - 1e-6)  # box inactive
    assert np.allclose(theta, expected, atol=1e-6, rtol=0)


def test_regulariser_trades_fit_for_distance_to_prior():
    nominal = TwoLinkArm.paper(nominal=True)
    prior = ini.random_theta0(CFG, 0)
    fits = [
        ini.nominal_theta0(CFG, nominal, seed=0, prior=prior, regulariser=lam)
        for lam in (1e-4, 1e-1, 1e4)
    ]
    dist = [np.linalg.norm(theta - prior) for theta, _ in fits]
    rms = [max(rep.rms_f) for _, rep in fits]
    assert dist[0] > dist[1] > dist[2] and dist[2] < 1e-2 * dist[0]  # closer to the prior
    assert rms[0] < rms[1] < rms[2]  # at a worse fit
    # rules that (almost) no training point fires keep their prior value, even at small lambda
    mu = ini.firing_matrix(CFG, ini.training_points(CFG, seed=0))
    silent = mu[0].max(axis=0) < 1e-8
    assert silent.sum() > 10
    assert np.allclose(fits[0][0][:N][silent], prior[:N][silent], atol=1e-5)


def test_priors_neutral_by_default_or_random_of_the_seed():
    nominal = TwoLinkArm.paper(nominal=True)
    theta, _ = ini.nominal_theta0(CFG, nominal, seed=7, regulariser=1e6)
    assert np.allclose(theta, ini.neutral_theta(CFG), atol=1e-3)
    assert np.all(theta.reshape(2, -1)[:, :N] == pytest.approx(0.0, abs=1e-3))
    theta, _ = ini.nominal_theta0(CFG, nominal, seed=7, regulariser=1e6, prior="random")
    assert np.allclose(theta, ini.random_theta0(CFG, 7), atol=1e-3)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"regulariser": 0.0}, "regulariser"),
        ({"regulariser": float("nan")}, "regulariser"),
        ({"prior": "zero"}, "prior"),
        ({"prior": np.zeros(7)}, "prior"),
        ({"points": np.zeros((32, 3))}, "points"),
        ({"targets": (np.zeros((32, 2)), np.zeros((31, 2)))}, "targets"),
    ],
)
def test_bad_input_is_named(kwargs, match):
    with pytest.raises(ValueError, match=match):
        ini.nominal_theta0(CFG, TwoLinkArm.paper(nominal=True), **kwargs)


def test_nominal_model_without_methods_is_rejected():
    with pytest.raises(TypeError, match="mass_matrix"):
        ini.nominal_theta0(CFG, object())
