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
from rmfc_codegen import driver as drv
from rmfc_codegen.build import build_closed_loop, initial_state
from rmfc_codegen.config import paper_config
from rmfc_codegen.driver import SUM_LANES
from rmfc_codegen.experiments.presets import DEFAULT_STEP
from rmfc_codegen.generate import generate
from rmfc_codegen.initialise import random_theta0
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
    """The generated rule sums take the rules as K blocks (one per label of the first input)
    of N / K entries, SUM_LANES entries per pass and the remainder after, and the unit names
    every piece the split driver calls."""
    cl = build_closed_loop(paper_config(), paper_dynamics)
    src = generate(cl).source
    start = src.index("static void rmfc_rule_sums(")
    body = src[start: src.index("\n}\n", start)]
    labels = cl.config.labels[0].count
    block = cl.controller.rules // labels
    assert f"i0 < {labels}; ++i0" in body and f"j + {SUM_LANES} <= {block}" in body
    assert f"j < {block}; ++j, ++l" in body  # the remainder, lane by lane
    for name in ("rmfc_rule_memberships", "rmfc_firing", "rmfc_strengths", "rmfc_rhs_sums",
                 "rmfc_rule_stage0", "rmfc_box_violation", "rmfc_linear_dots"):
        assert name in src


# ---- phi without a square root per rule (driver.PHI_SPLIT) ----

def test_phi_polynomial_is_the_square_root_on_its_interval():
    # the polynomial the C evaluates for sqrt(1 - mu_j), mu_j <= PHI_SPLIT, in Horner's form
    x = np.linspace(0.0, drv.PHI_SPLIT, 100_001)
    p = np.zeros_like(x)
    for c in reversed(drv.phi_polynomial()):
        p = p * x + c
    assert np.max(np.abs(p - np.sqrt(1.0 - x))) <= 4e-16
    assert len(drv.phi_polynomial()) == drv.PHI_DEGREE + 1


@pytest.mark.parametrize("rule_base", ["grid", "per-joint"])
def test_phi_at_label_centres_and_far_out_equals_the_vm(paper_dynamics, rule_base):
    # states where one rule fires at 1 and several past PHI_SPLIT (every input on a label's
    # centre), between centres, and far outside the labels (phi tiny): the first step's
    # tau, which reads phi through a_LR phi, and its end state as the VM's
    config = _with_d0(paper_config(rule_base=rule_base), 1e3)
    cl = build_closed_loop(config, paper_dynamics)
    rng = np.random.default_rng(3)
    theta0 = initialise_theta(cl, rng)
    n = config.n
    for point in ([0.0, 0.8, 0.0, -0.8], [-1.8, 0.0, 1.8, 0.8], [0.4, -0.4, 1.3, -1.3],
                  [3.5, -4.0, 3.0, 5.0], [0.79, 0.01, -0.02, 0.81]):
        q0, qd0 = np.array(point[:n]), np.array(point[n:])
        x0 = initial_state(cl, theta0, q0=q0)
        x0[cl.qd] = qd0
        x0[cl.vartheta] = 5.0  # a_LR phi matters in tau
        runs = {b: simulate(cl, x0, STEP, STEP, theta0=theta0, output_every=1, backend=b,
                            progress=False) for b in ("vm", "driver")}
        for field in ("tau", "ghat"):
            a, b = getattr(runs["driver"], field), getattr(runs["vm"], field)
            assert np.max(np.abs(a - b) / np.maximum(1.0, np.abs(b))) <= 1e-12, (point, field)
        scale = np.maximum(1.0, np.abs(runs["vm"].x_final))
        assert np.max(np.abs(runs["driver"].x_final - runs["vm"].x_final) / scale) <= 1e-12


def initialise_theta(cl, rng):
    """theta around the middle of its box (the projection inactive), random."""
    ad = cl.config.adaptation
    rules = cl.controller.rules
    parts = []
    for i in range(cl.config.n):
        mid = 0.5 * (ad.omega_min[i] + ad.omega_max[i])
        half = 0.5 * (ad.omega_max[i] - ad.omega_min[i])
        parts.append(rng.uniform(-0.5, 0.5, rules) * ad.beta_max[i])
        parts.append(mid + rng.uniform(-0.5, 0.5, rules + 1) * half)
    return np.concatenate(parts)


# ---- the RK4 driver's shortcuts over theta (driver.RAW_SLACK, driver.LINEAR_STAGES) ----

def _adapting_run(cl, x0, theta0, horizon):
    """The split driver's run (its C compiled once per closed loop object and process)."""
    return simulate(cl, x0, horizon, STEP, theta0=theta0, output_every=10, backend="driver",
                    progress=False)


def test_raw_rate_shortcut_changes_no_bit(paper_dynamics, monkeypatch):
    # with beta far inside its box and omega half at its edges, the run with the
    # projection's shortcut and the run that never takes it (RAW_SLACK so large that no part
    # is ever proven inside) are the same bits; linear stages off in both
    monkeypatch.setattr(drv, "LINEAR_STAGES", False)
    cl = build_closed_loop(_with_d0(paper_config(), 0.0), paper_dynamics)
    rng = np.random.default_rng(11)
    x0, theta0 = _edge_state(cl, rng, 0.4)
    x0[cl.theta] = initialise_theta(cl, rng)
    omega = [slice(b.theta_start + b.rules, b.theta_start + 2 * b.rules + 1)
             for b in cl.rule_blocks]
    x0[omega[0]][::2] = cl.config.adaptation.omega_min[0]  # joint 1's omega at its edge
    shortcut = _adapting_run(cl, x0, theta0, 0.05)
    monkeypatch.setattr(drv, "RAW_SLACK", 1e300)
    never = _adapting_run(dataclasses.replace(cl), x0, theta0, 0.05)  # (compiled anew)
    assert np.array_equal(shortcut.x_final, never.x_final)
    assert np.array_equal(shortcut.tau, never.tau)
    assert shortcut.box_violation_max == never.box_violation_max


@pytest.mark.parametrize("rule_base", ["grid", "per-joint"])
def test_linear_stages_agree_with_stage_by_stage_passes(paper_dynamics, monkeypatch, rule_base):
    # beta inside its box (linear stages), omega at its edges (stage by stage, projected):
    # one step as the VM's to 1e-12; 0.2 s of the paper's scenario with both joints adapting
    # (d0 = 0) at rmfc paper's RK4 step as the run without linear stages to 1e-9 (the
    # issue's bound for a trajectory)
    config = _with_d0(paper_config(rule_base=rule_base), 0.0)
    cl = build_closed_loop(config, paper_dynamics)
    rng = np.random.default_rng(13)
    x0, theta0 = _edge_state(cl, rng, 0.4)
    for b in cl.rule_blocks:  # beta strictly inside: every entry within 60 % of its bound
        x0[b.theta_start: b.theta_start + b.rules] = rng.uniform(-0.6, 0.6, b.rules) * (
            b.beta_box[1])
    runs = {bk: simulate(cl, x0, 2 * STEP, STEP, theta0=theta0, output_every=1, backend=bk,
                         progress=False) for bk in ("vm", "driver")}
    scale = np.maximum(1.0, np.abs(runs["vm"].x_final))
    assert np.max(np.abs(runs["driver"].x_final - runs["vm"].x_final) / scale) <= 1e-12
    theta0 = random_theta0(config, 0)
    x0 = initial_state(cl, theta0)
    step = DEFAULT_STEP

    def run(closed_loop):
        return simulate(closed_loop, x0, 0.2, step, theta0=theta0, output_every=64,
                        backend="driver", progress=False).x_final

    linear = run(cl)
    monkeypatch.setattr(drv, "LINEAR_STAGES", False)
    passes = run(dataclasses.replace(cl))  # (compiled anew)
    assert np.any(linear[cl.theta] != x0[cl.theta])
    assert np.max(np.abs(linear - passes) / np.maximum(1.0, np.abs(passes))) <= 1e-9


def test_linear_stages_hand_back_where_the_box_comes_near(paper_dynamics):
    # beta entries from 1e-9 to 1e-2 of its bound, on both sides, so that for some of them
    # the proof holds at the step's start and fails at a later stage (the part then leaves
    # its linear stages mid-step) and for others the projection acts: each one step as the
    # VM's
    cl = build_closed_loop(_with_d0(paper_config(), 0.0), paper_dynamics)
    rng = np.random.default_rng(17)
    for gap in 10.0 ** np.arange(-9, -1):
        x0, theta0 = _edge_state(cl, rng, 0.4)
        for b in cl.rule_blocks:
            beta = rng.uniform(-0.5, 0.5, b.rules) * b.beta_box[1]
            beta[rng.integers(0, b.rules)] = b.beta_box[1] - gap
            beta[rng.integers(0, b.rules)] = b.beta_box[0] + gap
            x0[b.theta_start: b.theta_start + b.rules] = beta
            theta0[b.p_start: b.p_start + b.rules] = -np.sign(beta) * b.beta_box[1] * 0.9
        runs = {bk: simulate(cl, x0, 3 * STEP, STEP, theta0=theta0, output_every=1,
                             backend=bk, progress=False) for bk in ("vm", "driver")}
        scale = np.maximum(1.0, np.abs(runs["vm"].x_final))
        err = np.max(np.abs(runs["driver"].x_final - runs["vm"].x_final) / scale)
        assert err <= 1e-12, (gap, err)
        assert runs["driver"].box_violation_max == pytest.approx(
            runs["vm"].box_violation_max, rel=1e-12, abs=1e-15)
