"""The exponential integrator of the closed loop's stiff block (rmfc_codegen.exponential,
stiff.etd2_step): phi_1, phi_2 against scipy's expm of the augmented matrix, exactness on a
linear stiff plant block, order 2 with an inexact linear part, and on the paper arm the
compiled loop against the VM: its split stage evaluation (the RK4 driver's C,
templates/split_stage.c.j2) to 1e-12 on a step and to the loop's own rounding over a run."""

from __future__ import annotations

from dataclasses import replace

import casadi as ca
import numpy as np
import pytest
import scipy.linalg

import derive
from rmfc_codegen import build, exponential, initialise, simulate, stiff
from rmfc_codegen.config import paper_config
from rmfc_codegen.experiments import presets, runner, setup
from rmfc_codegen.generate import generate
from rmfc_codegen.run_plan import make_plan
from tests.test_compile import quick_build
from tests.test_driver_split import _edge_state
from tests.test_stiff import _pendulum, _toy, assert_second_order


def _phis_expm(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """phi_1, phi_2 of a from scipy's expm of [[A, I, 0], [0, 0, I], [0, 0, 0]]."""
    m = a.shape[0]
    big = np.zeros((3 * m, 3 * m))
    big[:m, :m], big[:m, m : 2 * m], big[m : 2 * m, 2 * m :] = a, np.eye(m), np.eye(m)
    e = scipy.linalg.expm(big)
    return e[:m, m : 2 * m], e[:m, 2 * m :]


def test_phi_functions_match_scipy_expm_up_to_the_norm_bound():
    rng = np.random.default_rng(5)
    n, h = 2, 1.5625e-5
    f = exponential.etd_factors(n, h)
    tested = 0
    for scale in (1e2, 1e4, 3e5, 1e6, 4e6):
        a = -rng.uniform(0.1, 1.0, n) * scale
        d = -rng.uniform(0.5, 1.0, n) * scale / 50
        b = rng.normal(size=(n, n))
        b = b @ b.T + np.eye(n)
        hl = h * np.block([[np.zeros((n, n)), np.eye(n)], [b @ np.diag(a), b @ np.diag(d)]])
        if np.abs(hl).sum(axis=0).max() > exponential.NORM_MAX:
            continue
        p1, p2 = (np.asarray(v) for v in f(a, d, b))
        r1, r2 = _phis_expm(hl)
        np.testing.assert_allclose(p1, r1, rtol=0, atol=1e-12 * np.abs(r1).max())
        np.testing.assert_allclose(p2, r2, rtol=0, atol=1e-12 * np.abs(r2).max())
        tested += 1
    assert tested >= 3
    # a general (non-plant) matrix at the bound itself
    a = rng.normal(size=(4, 4))
    a *= exponential.NORM_MAX / np.abs(a).sum(axis=0).max()
    a -= 40 * np.eye(4)  # keep e^A representable
    got = [np.asarray(ca.Function("p", [s := ca.SX.sym("a", 4, 4)],
                                  list(exponential.phi_blocks(s)[1:]))(a)[k]) for k in (0, 1)]
    for g, r in zip(got, _phis_expm(a), strict=True):
        np.testing.assert_allclose(g, r, rtol=0, atol=1e-11 * np.abs(r).max())


def test_etd2_is_exact_on_a_linear_stiff_plant_block():
    # q'' = -2 lam qd - lam^2 q + c (double pole -lam, lam h = 20, far outside RK4's
    # interval), L the exact Jacobian: the remainder N = [0; c] is constant, so the step is
    # the exact flow e^{hL} x + h phi_1(hL) N, here from scipy's expm of the augmented matrix
    lam, h, c = 2e6, 1e-5, 3e6
    sl = _toy(lambda x, t: ca.vertcat(x[1], -2 * lam * x[1] - lam**2 * x[0] + c, 0 * x[2]),
              lambda x: (ca.MX(-(lam**2)), ca.MX(-2 * lam), ca.MX(1.0)), varphi=True)
    f = stiff.etd2_step(sl, h)
    x = np.array([1e-3, -3e2, 0.5])
    got = np.asarray(f(x, 0.0, np.zeros(2), 0.0)[0]).ravel()
    hl = h * np.array([[0.0, 1.0], [-(lam**2), -2 * lam]])
    p1, _ = _phis_expm(hl)
    want = scipy.linalg.expm(hl) @ x[:2] + h * p1 @ np.array([0.0, c])
    # (the update x + h (...) cancels x down to want: rounding of |x| * 1e-16 each)
    np.testing.assert_allclose(got[:2], want, rtol=1e-9, atol=1e-13 * np.abs(x[:2]).max())
    assert got[2] == x[2]


def test_etd2_is_second_order_with_an_inexact_linear_part():
    # the linear part deliberately wrong (as in test_stiff's ROS2 test): the remainder is
    # explicit, ETD2RK keeps order 2, so halving h divides the error at t = 1 by 4
    sl = _toy(_pendulum, lambda x: (-0.5 * ca.cos(x[0]), ca.MX(0.3), ca.MX(1.0)), varphi=True)
    assert_second_order(lambda h: stiff.etd2_step(sl, h))


def _scenario(scenario: str) -> tuple:
    """(config, plant dynamics, theta0) of one of the paper's scenarios, seed 0."""
    config = presets.scenario_config(paper_config(), scenario, 0)
    plant = derive.derive_dynamics(derive.paper_arm())
    if scenario.startswith("nominal"):
        model = derive.derive_dynamics(derive.paper_arm(nominal=True))
        theta0 = np.asarray(initialise.nominal_theta0(config, model, seed=0)[0], dtype=float)
    else:
        theta0 = initialise.random_theta0(config, 0)
    return config, plant, theta0


@pytest.mark.parametrize("scenario", ["nominal-clean", "random-clean"])
def test_compiled_etd2_equals_vm(scenario):
    # nominal-clean from q = q_M starts in every joint's dead zone (the gated path, then the
    # full one); random-clean takes the full path from the start
    config, plant, theta0 = _scenario(scenario)
    cl = build.build_closed_loop(config, plant)
    x0 = build.initial_state(cl, theta0)
    plan = make_plan(cl, x0, 0.004, 1 / 64000, None, theta0, 8, 0.0)
    vm = stiff.run_vm(cl, plant, plan, every_step=True, method="etd2")
    c = stiff.run_compiled(cl, plant, plan, every_step=True, chunk_steps=40, method="etd2")
    assert np.abs(vm.x_final - c.x_final).max() <= 1e-12 * np.abs(vm.x_final).max()
    np.testing.assert_allclose(c.records, vm.records, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(c.tau_steps, vm.tau_steps, rtol=1e-12, atol=1e-10)
    per = c.tau_steps.reshape(cl.config.n, -1, 8)
    np.testing.assert_allclose(c.tau_mean, per.mean(axis=2), rtol=1e-12, atol=1e-9)
    np.testing.assert_array_equal(c.tau_max, per.max(axis=2))


def test_crossing_substeps_compiled_equal_vm(monkeypatch):
    # a threshold of 1e-4 makes nearly every step of random-clean's first 2 ms take the
    # substep branch (8 ETD2 steps of h/8), so that branch is what VM and C are compared on;
    # it does change the run (against the default threshold)
    config = presets.scenario_config(paper_config(), "random-clean", 0)
    plant = derive.derive_dynamics(derive.paper_arm())
    theta0 = initialise.random_theta0(config, 0)
    runs, default = {}, stiff.CROSSING_JUMP
    for jump in (default, 1e-4):
        monkeypatch.setattr(stiff, "CROSSING_JUMP", jump)
        cl = build.build_closed_loop(config, plant)
        x0 = build.initial_state(cl, theta0)
        plan = make_plan(cl, x0, 0.002, 1 / 64000, None, theta0, 8, 0.0)
        vm = stiff.run_vm(cl, plant, plan, every_step=True, method="etd2")
        c = stiff.run_compiled(cl, plant, plan, every_step=True, chunk_steps=40,
                               method="etd2")
        np.testing.assert_allclose(c.x_final, vm.x_final, rtol=1e-12,
                                   atol=1e-12 * np.abs(vm.x_final).max())
        np.testing.assert_allclose(c.tau_steps, vm.tau_steps, rtol=1e-12, atol=1e-10)
        runs[jump] = c.x_final
    assert np.abs(runs[1e-4] - runs[default]).max() > 1e-9


@pytest.mark.parametrize("scenario", ["nominal-clean", "random-clean"])
def test_etd2_at_the_old_step_matches_converged_rk4(scenario):
    # 0-0.5 s, ETD2 at 1/64 ms against RK4 at 1/256 ms (converged: docs/step-study.md): the
    # RMS of q - q_M, max |tau| (the first millisecond's peak: ROS2 at 1/64 ms has joint 2
    # 42 % high) and tau's total variation, all over every step, within 1 % (measured
    # < 0.42 %; over 0-4 s and 20 s of all four scenarios < 0.9 %, docs/exponential-layer.md)
    config, plant, theta0 = _scenario(scenario)
    figures = []
    for method, per_ms in (("etd2", 64), ("rk4", 256)):
        cl = build.build_closed_loop(config, plant)
        tr = simulate.simulate(cl, build.initial_state(cl, theta0), 0.5, 1e-3 / per_ms,
                               theta0=theta0, backend="driver", output_every=per_ms,
                               progress=False, method=method, plant=plant, tau_stats=True)
        peak = np.maximum(np.abs(tr.tau_max).max(axis=0), np.abs(tr.tau_min).max(axis=0))
        figures.append(np.concatenate([np.sqrt(np.mean((tr.q - tr.qM) ** 2, axis=0)), peak,
                                       tr.tau_tv]))
    change = np.abs(figures[0] - figures[1]) / np.abs(figures[1])
    assert change.max() < 0.01, (figures, change)


# --- the split stage evaluation of the compiled loop (the RK4 driver's: rmfc_codegen.driver) --
def _split_text(source: str, prefix: str) -> str:
    """The split stage's C (templates/split_stage.c.j2) of a unit, its prefix made generic."""
    start = source.index("/* fmax and fmin as CasADi's generated C has them")
    stop = source.index("\n}\n", source.index(f"casadi_real {prefix}_box_violation(")) + 3
    return source[start:stop].replace(prefix + "_", "P_")


def test_etd2_loop_shares_the_rk4_drivers_split_stage_c():
    # the same C (firing strengths, lane sums, rule-stage loops, box check) in both units;
    # the closed loop without its split gets the full-rhs stages (no rule-stage loops)
    plant = derive.derive_dynamics(derive.paper_arm())
    cl = build.build_closed_loop(paper_config(), plant)
    etd = stiff.generate_compiled(cl, plant, 1 / 64000, "etd2").source
    rk4 = generate(cl).source
    assert _split_text(etd, stiff.ETD_PREFIX) == _split_text(rk4, "rmfc")
    for name in ("_rule_memberships(", "_k1_sums(", "_rhs2_sums(", "_rule_stage1(",
                 "_box_violation(x, ext)"):
        assert stiff.ETD_PREFIX + name in etd
    unsplit = stiff.generate_compiled(replace(cl, rule_blocks=()), plant, 1 / 64000, "etd2")
    assert "_rule_stage0" not in unsplit.source and f"{stiff.ETD_PREFIX}_k1_still" in (
        unsplit.source)


@pytest.mark.parametrize(("rule_base", "adapting"),
                         [("grid", False), ("grid", True), ("per-joint", True)])
def test_split_etd2_step_equals_the_vm_step(rule_base, adapting):
    # two ETD2 steps from a state with theta at its box edges (the projection's factor
    # strictly between 0 and 1 for some entries) and vartheta past its bound: the split C
    # (rule sums in lanes) against the VM to 1e-12 relative, in the dead zone and out of it,
    # with the grid's one firing-strength vector and with one per joint
    config = paper_config(rule_base=rule_base)
    config = replace(config, adaptation=replace(config.adaptation,
                                                d0=(0.0 if adapting else 1e3,) * config.n))
    plant = derive.derive_dynamics(derive.paper_arm())
    cl = build.build_closed_loop(config, plant)
    x0, theta0 = _edge_state(cl, np.random.default_rng(5 + adapting), 0.4 * adapting)
    plan = make_plan(cl, x0, 2 / 64000, 1 / 64000, None, theta0, 1, 0.0)
    vm = stiff.run_vm(cl, plant, plan, every_step=True, method="etd2")
    c = stiff.run_compiled(cl, plant, plan, every_step=True, method="etd2")
    assert np.any(np.abs(vm.x_final - x0)[cl.theta] > 0) == adapting
    scale = np.maximum(1.0, np.abs(vm.x_final))
    assert np.max(np.abs(c.x_final - vm.x_final) / scale) <= 1e-12
    np.testing.assert_allclose(c.tau_steps, vm.tau_steps, rtol=1e-12, atol=1e-12)
    # theta past its box by up to 0.01, vartheta by 0.002: the C box check after each step
    assert vm.box_violation_max > 1e-3
    assert c.box_violation_max == pytest.approx(vm.box_violation_max, rel=1e-12)


def test_split_etd2_run_equals_vm_to_the_loops_rounding():
    # 0.1 s started off the reference with noise: the dead zones switch (both ways, one joint
    # at a time too); the split loop (the sums in another order) stays within 10 times the
    # spread one ulp in q_1(0) causes, plus 1e-12 of the scale (tests/test_generate.py)
    config = paper_config()
    plant = derive.derive_dynamics(derive.paper_arm())
    cl = build.build_closed_loop(config, plant)
    rng = np.random.default_rng(3)
    theta0 = np.concatenate([np.concatenate([rng.uniform(-10, 10, cl.controller.rules),
                                             rng.uniform(0.02, 0.06, cl.controller.rules + 1)])
                             for _ in range(config.n)])
    x0 = build.initial_state(cl, theta0, q0=np.asarray(config.reference.q0) + [0.6, -0.5])
    noise = rng.uniform(-0.02, 0.02, (100, 2 * config.n))
    nudged = np.array(x0)
    nudged[0] = np.nextafter(nudged[0], np.inf)
    runs = {}
    for key, loop, start, run in (("vm", cl, x0, stiff.run_vm),
                                  ("split", cl, x0, stiff.run_compiled),
                                  ("nudged", cl, nudged, stiff.run_compiled)):
        plan = make_plan(loop, start, 0.1, 1 / 64000, noise, theta0, 16, 0.0)
        runs[key] = run(loop, plant, plan, every_step=True, method="etd2")
    rec = runs["vm"].records  # [q; qd; qM; qdM; ...] at each period's start
    n = config.n
    xs = np.tile(x0, (rec.shape[1], 1))
    xs[:, : 4 * n] = rec[: 4 * n].T
    t = np.arange(rec.shape[1]) * 16 / 64000
    gates = {tuple(int(v) for v in np.asarray(cl.gates(xs[k], t[k], noise[int(t[k] * 1e3)],
                                                        theta0)).ravel())
             for k in range(len(t))}
    assert (0, 0) in gates and (1, 1) in gates and {(0, 1), (1, 0)} & gates, gates
    for field in ("x_final", "records", "tau_steps"):
        a, b = getattr(runs["split"], field), getattr(runs["vm"], field)
        spread = np.max(np.abs(getattr(runs["nudged"], field) - a))
        assert np.max(np.abs(a - b)) <= 10 * spread + 1e-12 * max(1.0, np.abs(b).max()), field


def test_simulate_defaults_to_etd2_capped_at_the_converged_step():
    """`rmfc simulate`'s default is the converged method at the arm's step or
    CONVERGED_STEP if smaller; RK4 on the backends that cannot run it; a given step stays."""
    assert presets.simulate_method_step(None, None, 2e-4, step_given=False) == (
        presets.CONVERGED_METHOD, presets.CONVERGED_STEP)
    assert presets.simulate_method_step(None, "driver", 1e-5, step_given=False) == (
        presets.CONVERGED_METHOD, 1e-5)
    assert presets.simulate_method_step(None, "numpy", 2e-4, step_given=False) == ("rk4", 2e-4)
    assert presets.simulate_method_step(None, None, 2e-4, step_given=True) == (
        presets.CONVERGED_METHOD, 2e-4)


def test_halving_etd2_on_a_three_link_arm_changes_no_figure_by_one_percent(monkeypatch):
    """planar_3link (per-joint rule base, its own design defaults), 0-1 s from its
    nominal theta0: ETD2 at 1/64 ms against 1/128 ms, RMS, max |tau| and tau's total
    variation within 1 % (docs/step-study.md, "Other arms": over 2 s 0.50 %, where RK4 at
    1/256 ms is still 26 % off in max |tau|). The two builds (700 kB of C each, phi
    unrolled for three joints) are most of the time: `quick_build`."""
    quick_build(monkeypatch)
    arm = derive.shipped_arm("planar_3link")
    base = setup.setup_for(arm)
    figures = []
    for step in (presets.CONVERGED_STEP, presets.CONVERGED_STEP / 2):
        e = presets.arm_experiment(replace(base, step=step), horizon=1.0,
                                   theta0="nominal", method="etd2", backend="driver")
        r = runner.run(e)
        figures.append(np.concatenate([r.summary["rms"]["0-2"], r.summary["max_tau"],
                                       np.asarray(r.trajectory.tau_tv)]))
    change = np.abs(figures[0] - figures[1]) / np.abs(figures[1])
    assert change.max() < 0.01, change


def test_unrolled_and_looped_factors_agree():
    """`etd_factors` is SX up to MAX_UNROLLED_ORDER and MX above; both are phi_1, phi_2 of
    the augmented matrix's exponential (SciPy's expm), here for 2 and 6 joints."""
    rng = np.random.default_rng(5)
    for n in (2, 6):
        h = presets.CONVERGED_STEP
        a, d = -rng.uniform(0, 3e5, n), -rng.uniform(0, 3e5, n)
        b = rng.normal(size=(n, n))
        b = b @ b.T + n * np.eye(n)
        p1, p2 = (np.asarray(v) for v in exponential.etd_factors(n, h)(a, d, b))
        m = 2 * n
        aug = np.zeros((3 * m, 3 * m))
        aug[:m, :m] = h * np.asarray(exponential.plant_matrix(ca.DM(a), ca.DM(d), ca.DM(b)))
        aug[:m, m:2 * m], aug[m:2 * m, 2 * m:] = np.eye(m), np.eye(m)
        e = scipy.linalg.expm(aug)
        np.testing.assert_allclose(p1, e[:m, m:2 * m], rtol=0, atol=1e-12 * np.abs(p1).max())
        np.testing.assert_allclose(p2, e[:m, 2 * m:], rtol=0, atol=1e-12 * np.abs(p2).max())
