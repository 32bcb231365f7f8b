"""The split driver (`rmfc_codegen.driver`, `build.ClosedLoop.rule_memberships` /
`rhs_sums` /
`rule_blocks`): the rule sums in lanes and the rule-level adaptation and box check in C give
one RK4 step of the VM's closed loop to 1e-12 relative, in and out of the dead zone, with the
projection and the box violation active."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import derive
from rmfc_codegen.build import build_closed_loop, initial_state
from rmfc_codegen.config import paper_config
from rmfc_codegen.driver import SUM_LANES
from rmfc_codegen.generate import generate
from rmfc_codegen.simulate import simulate

STEP = 2.5e-4  # one RK4 step: rounding is not yet amplified by the loop


@pytest.fixture(autouse=True)
def _cache(tmp_path_factory, monkeypatch):
    monkeypatch.setenv("RMFC_CACHE_DIR", str(tmp_path_factory.getbasetemp() / "split-cache"))


@pytest.fixture(scope="module")
def paper_dynamics():
    return derive.derive_dynamics(derive.paper_arm())


def _with_d0(config, d0):
    """config with dead zone d0 for every joint: 0 adapts always, a wide one never."""
    return dataclasses.replace(
        config, adaptation=dataclasses.replace(config.adaptation, d0=(d0,) * config.n))


def _edge_state(cl, rng, offset):
    """A state `offset` off the reference (0: s = 0, inside the dead zone) with theta around
    its box edges (the projection's factor strictly between 0 and 1 for some entries, 1 for
    others) and vartheta past its bound."""
    ad = cl.config.adaptation
    rules = cl.controller.rules
    theta = []
    for i in range(cl.config.n):
        beta = rng.uniform(-1, 1, rules) * ad.beta_max[i]
        beta[::3] = ad.beta_max[i] + rng.uniform(-0.01, 0.01, beta[::3].size)
        omega = rng.uniform(ad.omega_min[i], ad.omega_max[i], rules + 1)
        omega[::4] = ad.omega_min[i] + rng.uniform(-0.01, 0.01, omega[::4].size)
        theta.append(np.concatenate([beta, omega]))
    theta = np.concatenate(theta)
    x0 = initial_state(cl, theta, q0=np.asarray(cl.config.reference.q0) + offset)
    x0[cl.vartheta] = np.asarray(ad.vartheta_max) + 0.002
    return x0, theta + rng.uniform(-0.05, 0.05, theta.size)


@pytest.mark.parametrize("rule_base", ["grid", "per-joint"])
@pytest.mark.parametrize("adapting", [False, True])
def test_split_driver_step_equals_the_vm_step(paper_dynamics, rule_base, adapting):
    config = paper_config(rule_base=rule_base)
    config = _with_d0(config, 0.0 if adapting else 1e3)
    cl = build_closed_loop(config, paper_dynamics)
    assert cl.rule_blocks and "_rule_sums" in generate(cl).source
    rng = np.random.default_rng(5 + adapting)
    x0, theta0 = _edge_state(cl, rng, 0.4 if adapting else 0.0)
    noise = rng.uniform(-0.01, 0.01, (1, 2 * config.n)) * adapting  # none: s = 0
    runs = {b: simulate(cl, x0, 2 * STEP, STEP, theta0=theta0, noise_samples=noise,
                        output_every=1, backend=b, progress=False) for b in ("vm", "driver")}
    vm, drv = runs["vm"], runs["driver"]
    moved = np.abs(vm.x_final - x0)[cl.theta]
    assert np.any(moved > 0) == adapting  # the dead zone holds theta in the paper's config
    scale = np.maximum(1.0, np.abs(vm.x_final))
    assert np.max(np.abs(drv.x_final - vm.x_final) / scale) <= 1e-12
    for field in ("tau", "ghat", "vartheta"):
        a, b = getattr(drv, field), getattr(vm, field)
        assert np.max(np.abs(a - b) / np.maximum(1.0, np.abs(b))) <= 1e-12, field
    # the box check in C: the VM's largest violation (vartheta past its bound by 0.002)
    assert vm.box_violation_max > 1e-3
    assert drv.box_violation_max == pytest.approx(vm.box_violation_max, rel=1e-12)


def test_rule_sums_run_in_lanes_over_every_rule(paper_dynamics):
    """The generated sums loop takes SUM_LANES entries per pass and the remainder after, and
    the unit names every piece the split driver calls."""
    cl = build_closed_loop(paper_config(), paper_dynamics)
    src = generate(cl).source
    rules = cl.controller.rules
    assert f"j + {SUM_LANES} <= {rules}" in src
    for name in ("rmfc_rule_memberships", "rmfc_firing", "rmfc_rhs_sums", "rmfc_rule_stage0",
                 "rmfc_box_violation"):
        assert name in src
