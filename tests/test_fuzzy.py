"""The fuzzy layer (eqs. 4-13): alpha-cut centroid, rule bases, firing strengths, phi."""

from __future__ import annotations

import itertools
from dataclasses import replace

import casadi as ca
import numpy as np
import pytest
from scipy.optimize import brentq

from rmfc_codegen.config import Labels, paper_config
from rmfc_codegen.fuzzy import (
    alpha_cut_centroid,
    consequent_membership,
    firing_strengths,
    phi_term,
    rule_base,
)


def _firing_fn(config):
    """xbar -> (N x n) firing strengths of config's rule base, through fuzzy.py."""
    xbar = ca.MX.sym("xbar", 2 * config.n)
    mu = firing_strengths(xbar, config.labels, rule_base(config))
    return ca.Function("mu", [xbar], [ca.horzcat(*mu)])


def _product(xbar, labels, inputs, picks):
    """Independent eq. (4)/(7): prod over read inputs of exp(-(x - m)^2 / a), plain floats."""
    value = 1.0
    for k, label in zip(inputs, picks, strict=True):
        m, a = labels[k].centres[label], labels[k].widths[label]
        value *= np.exp(-((xbar[k] - m) ** 2) / a)
    return value


def test_alpha_cut_centroid_closed_form_matches_root_finding():
    # eq. 12 against the midpoint of {tau : mu_B~(tau) >= mu} found from eq. 6 by brentq.
    rng = np.random.default_rng(1)
    for _ in range(300):
        c = rng.uniform(-50, 50)
        a_left, a_right = rng.uniform(0.05, 5.0, size=2)
        omega = rng.uniform(0.05, 3.0)
        mu = rng.uniform(1e-4, 0.999)

        def above(tau, c=c, a_left=a_left, a_right=a_right, omega=omega, mu=mu):
            return consequent_membership(tau, c, a_left, a_right, omega) - mu

        reach = 10.0 * max(a_left, a_right) / omega / np.sqrt(mu)
        tau_p = brentq(above, c - reach, c, xtol=1e-13, rtol=1e-15)
        tau_q = brentq(above, c, c + reach, xtol=1e-13, rtol=1e-15)
        numeric = (tau_p + tau_q) / 2.0
        closed = alpha_cut_centroid(c, a_left, a_right, omega, mu)
        assert closed == pytest.approx(numeric, rel=1e-9, abs=1e-9)


def test_alpha_cut_centroid_matches_dense_sampling():
    # The same centroid as the mean of densely sampled points of the alpha-cut.
    rng = np.random.default_rng(2)
    for _ in range(8):
        c, omega, mu = rng.uniform(-5, 5), rng.uniform(0.2, 2.0), rng.uniform(0.05, 0.95)
        a_left, a_right = rng.uniform(0.2, 3.0, size=2)
        tau = np.linspace(c - 100, c + 100, 2_000_001)
        cut = tau[consequent_membership(tau, c, a_left, a_right, omega) >= mu]
        assert alpha_cut_centroid(c, a_left, a_right, omega, mu) == pytest.approx(
            cut.mean(), abs=2e-4
        )


@pytest.mark.parametrize("n", [1, 2, 3])
def test_rule_counts(n):
    labels = (Labels(centres=(-1.0, 0.0, 1.0), widths=(0.5, 0.5, 0.5)),) * (2 * n)
    grid = rule_base(replace(paper_config(), n=n, labels=labels, rule_base="grid"))
    per_joint = rule_base(replace(paper_config(), n=n, labels=labels, rule_base="per-joint"))
    assert [grid.rules(i) for i in range(n)] == [3 ** (2 * n)] * n
    assert [per_joint.rules(i) for i in range(n)] == [9] * n
    assert per_joint.inputs == tuple((i, n + i) for i in range(n))


def test_grid_firing_strengths_equal_explicit_products():
    config = paper_config()  # K = 5, n = 2: N = 625
    fn = _firing_fn(config)
    rng = np.random.default_rng(3)
    for _ in range(5):
        xbar = rng.uniform(-2.5, 2.5, size=4)
        mu = np.asarray(fn(xbar))
        assert mu.shape == (625, 2)
        assert np.array_equal(mu[:, 0], mu[:, 1])  # the grid is shared by both joints
        for _ in range(40):
            picks = tuple(int(v) for v in rng.integers(0, 5, size=4))
            j = np.ravel_multi_index(picks, (5, 5, 5, 5))  # first input slowest
            expected = _product(xbar, config.labels, range(4), picks)
            assert mu[j, 0] == pytest.approx(expected, rel=1e-12, abs=1e-300)


def test_per_joint_firing_strengths_equal_explicit_products():
    labels = (
        Labels(centres=(-1.0, 0.0, 1.0), widths=(0.3, 0.5, 0.7)),
        Labels(centres=(-2.0, -0.5, 0.5, 2.0), widths=(1.0, 1.0, 1.0, 1.0)),
        Labels(centres=(-1.5, 1.0, 0.0, 1.5), widths=(0.2, 0.4, 0.6, 0.8)),
        Labels(centres=(0.0, 1.0, 2.0), widths=(2.0, 1.0, 0.5)),
    )
    # joint 1 reads (qbar_1, qdbar_1): 3 x 4 labels; joint 2 (qbar_2, qdbar_2): 4 x 3
    config = replace(paper_config(), labels=labels, rule_base="per-joint")
    fn = _firing_fn(config)
    rng = np.random.default_rng(4)
    for _ in range(5):
        xbar = rng.uniform(-2.0, 2.0, size=4)
        mu = np.asarray(fn(xbar))
        for joint, inputs in enumerate(((0, 2), (1, 3))):
            shape = tuple(labels[k].count for k in inputs)
            for j, picks in enumerate(itertools.product(*[range(s) for s in shape])):
                expected = _product(xbar, labels, inputs, picks)
                assert mu[j, joint] == pytest.approx(expected, rel=1e-12)


def test_label_table_matches_firing_order():
    base = rule_base(paper_config(rule_base="per-joint"))
    table = base.label_table(1)
    assert table.shape == (25, 2)
    assert [tuple(r) for r in table] == list(itertools.product(range(5), range(5)))


def test_phi_equals_sum_of_mu_sqrt_inverse_minus_one():
    rng = np.random.default_rng(5)
    mu = rng.uniform(1e-6, 1.0, size=200)
    expected = np.sum(mu * np.sqrt(1.0 / mu - 1.0))
    assert float(phi_term(ca.DM(mu))) == pytest.approx(expected, rel=1e-12)


def test_phi_is_finite_for_strengths_rounded_past_one_or_zero():
    mu = ca.DM([1.0 + 1e-15, -1e-300, 0.0, 1.0, 0.5])
    value = float(phi_term(mu))
    assert np.isfinite(value)
    assert value == pytest.approx(0.5)
