"""The ROS2 integrator of the closed loop's stiff block (rmfc_codegen.stiff): its order with
an inexact Jacobian, its damping of a stiff mode, its small solve, and on the paper arm the
compiled loop against the VM and tau's per-period statistics against every step's tau."""

from __future__ import annotations

from types import SimpleNamespace

import casadi as ca
import numpy as np
import pytest

import derive
from rmfc_codegen import build, exponential, initialise, simulate, stiff
from rmfc_codegen.config import paper_config
from rmfc_codegen.experiments import presets
from rmfc_codegen.run_plan import make_plan


def _toy(rhs_expr, terms_expr, varphi: bool = False) -> stiff.StiffLoop:
    """A one-joint 'closed loop' x = [q, qd, z] with the given rhs and stiff terms (varphi:
    the terms end with a varphi of 0, as ETD2's take them; tests/test_exponential.py)."""
    x, t = ca.MX.sym("x", 3), ca.MX.sym("t")
    nz, p = ca.MX.sym("noise", 2), ca.MX.sym("p", 1)
    args = [x, t, nz, p]
    rhs = ca.Function("rhs", args, [rhs_expr(x, t)])
    a, d, b = terms_expr(x)
    terms = ca.Function("terms", args, [a, d, b, x[0], x[1]] + ([0 * x[0]] if varphi else []))
    cl = SimpleNamespace(config=SimpleNamespace(n=1), n_x=3, n_p=1, q=slice(0, 1),
                         qd=slice(1, 2))
    return stiff.StiffLoop(cl, terms, rhs, False)


def _integrate(step: ca.Function, x0: np.ndarray, h: float, steps: int) -> np.ndarray:
    """`steps` steps of size h of a step function f(x, t, noise, p) from x0."""
    x = np.asarray(x0, dtype=float)
    for k in range(steps):
        x = np.asarray(step(x, k * h, np.zeros(2), 0.0)[0]).ravel()
    return x


def _pendulum(x, t):
    return ca.vertcat(x[1], -ca.sin(x[0]) + 0.1 * ca.cos(t), -x[2] + x[0])


def assert_second_order(step_of) -> None:
    """The error at t = 1 of the step functions step_of(h) on _pendulum, against CVODES at
    1e-13, falls by 4 (3.6-4.4) each time h halves (1/40, 1/80, 1/160)."""
    x0 = np.array([1.0, 0.0, 0.2])
    xs, ts = ca.MX.sym("x", 3), ca.MX.sym("t")
    ref = ca.integrator("ref", "cvodes", {"x": xs, "t": ts, "ode": _pendulum(xs, ts)}, 0, 1.0,
                        {"abstol": 1e-13, "reltol": 1e-13})
    exact = np.asarray(ref(x0=x0)["xf"]).ravel()
    errors = [np.abs(_integrate(step_of(1.0 / m), x0, 1.0 / m, m) - exact).max()
              for m in (40, 80, 160)]
    ratios = [errors[i] / errors[i + 1] for i in range(2)]
    assert all(3.6 < r < 4.4 for r in ratios), (errors, ratios)


def test_ros2_is_second_order_with_an_inexact_jacobian():
    # J's plant block deliberately wrong (half of -cos q, nothing for qd): a W-method keeps
    # its order, so halving h divides the error at t = 1 by 4.
    sl = _toy(_pendulum, lambda x: (-0.5 * ca.cos(x[0]), ca.MX(0.3), ca.MX(1.0)))
    assert_second_order(lambda h: stiff.ros2_step(sl, h))


def test_ros2_damps_a_stiff_mode_without_alternating_sign():
    # q'' = -2 lam qd - lam^2 q (double pole -lam), lam h = 1e4: explicit RK4 explodes
    # (|lam h| > 2.785); ROS2's stability function (1 + (1 - 2 gamma) z) / (1 - gamma z)^2 is
    # positive and below 1 for z < 0, so q decays monotonically.
    lam, h = 1e8, 1e-4
    sl = _toy(lambda x, t: ca.vertcat(x[1], -2 * lam * x[1] - lam**2 * x[0], 0 * x[2]),
              lambda x: (ca.MX(-(lam**2)), ca.MX(-2 * lam), ca.MX(1.0)))
    f = stiff.ros2_step(sl, h)
    x, qs = np.array([1.0, 0.0, 0.0]), [1.0]
    for k in range(20):
        x = np.asarray(f(x, k * h, np.zeros(2), 0.0)[0]).ravel()
        qs.append(x[0])
    assert all(0 <= b < a for a, b in zip(qs, qs[1:], strict=False)), qs
    assert abs(qs[-1]) < 1e-6


def test_solve_small_matches_numpy():
    rng = np.random.default_rng(3)
    for n in (1, 2, 3):
        h_inv = rng.normal(size=(n, n))
        h_inv = h_inv @ h_inv.T + n * np.eye(n)
        dpos = rng.uniform(0.1, 10.0, n)
        m = np.eye(n) + 0.7 * h_inv @ np.diag(dpos)
        rhs = rng.normal(size=n)
        ms, bs = ca.MX.sym("m", n, n), ca.MX.sym("b", n)
        got = np.asarray(ca.Function("s", [ms, bs], [exponential.solve_small(ms, bs)])(m, rhs))
        np.testing.assert_allclose(got.ravel(), np.linalg.solve(m, rhs), rtol=1e-12)


@pytest.fixture(scope="module")
def paper_loop():
    config = presets.scenario_config(paper_config(), "random-clean", 0)
    plant = derive.derive_dynamics(derive.paper_arm())
    theta0 = initialise.random_theta0(config, 0)
    cl = build.build_closed_loop(config, plant)
    return cl, plant, theta0, build.initial_state(cl, theta0)


def test_compiled_ros2_equals_vm_and_tau_statistics_match_every_step(paper_loop):
    cl, plant, theta0, x0 = paper_loop
    h, every = 1 / 32000, 8
    plan = make_plan(cl, x0, 0.004, h, None, theta0, every, 0.0)
    vm = stiff.run_vm(cl, plant, plan, every_step=True)
    c = stiff.run_compiled(cl, plant, plan, every_step=True, chunk_steps=24)
    assert np.abs(vm.x_final - c.x_final).max() <= 1e-12 * np.abs(vm.x_final).max()
    np.testing.assert_allclose(c.records, vm.records, rtol=1e-12, atol=1e-12)
    # independent recomputation from tau at every step
    per = c.tau_steps.reshape(cl.config.n, -1, every)
    np.testing.assert_allclose(c.tau_mean, per.mean(axis=2), rtol=1e-12, atol=1e-9)
    np.testing.assert_array_equal(c.tau_min, per.min(axis=2))
    np.testing.assert_array_equal(c.tau_max, per.max(axis=2))
    # the record's tau is the first step's of each period
    np.testing.assert_array_equal(c.records[5 * cl.config.n : 6 * cl.config.n], per[:, :, 0])


def test_compiled_ros2_in_the_dead_zone_equals_vm():
    # nominal-clean from q = q_M: every joint starts in its dead zone, so the compiled loop
    # takes its gated path (k1_still, rhs_still, no theta pass) and later the full one
    config = presets.scenario_config(paper_config(), "nominal-clean", 0)
    model = derive.derive_dynamics(derive.paper_arm(nominal=True))
    plant = derive.derive_dynamics(derive.paper_arm())
    theta0 = np.asarray(initialise.nominal_theta0(config, model, seed=0)[0], dtype=float)
    cl = build.build_closed_loop(config, plant)
    x0 = build.initial_state(cl, theta0)
    gates0 = np.asarray(cl.gates(x0, 0.0, np.zeros(4), theta0)).ravel()
    assert np.all(gates0 == 0)
    plan = make_plan(cl, x0, 0.004, 1 / 32000, None, theta0, 8, 0.0)
    vm = stiff.run_vm(cl, plant, plan, every_step=True)
    c = stiff.run_compiled(cl, plant, plan, every_step=True, chunk_steps=40)
    assert np.abs(vm.x_final - c.x_final).max() <= 1e-12 * np.abs(vm.x_final).max()
    np.testing.assert_allclose(c.records, vm.records, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(c.tau_steps, vm.tau_steps, rtol=1e-12, atol=1e-10)
    np.testing.assert_allclose(c.tau_tv, np.abs(np.diff(vm.tau_steps, axis=1)).sum(axis=1),
                               rtol=1e-9)
    assert c.box_violation_max == pytest.approx(vm.box_violation_max, rel=1e-12, abs=1e-15)


def test_simulate_ros2_fills_tau_statistics(paper_loop):
    cl, plant, theta0, x0 = paper_loop
    tr = simulate.simulate(cl, x0, 0.002, 1 / 16000, theta0=theta0, backend="driver",
                           output_every=4, progress=False, method="ros2", plant=plant,
                           tau_every_step=True)
    assert tr.tau_mean.shape == (tr.t.size - 1, cl.config.n)
    assert tr.tau_steps.shape == (32, cl.config.n)
    np.testing.assert_array_equal(tr.tau[:-1], tr.tau_steps[::4])
    with pytest.raises(ValueError, match="plant"):
        simulate.simulate(cl, x0, 0.002, 1 / 16000, backend="driver", method="ros2")


def test_halving_the_ros2_step_keeps_the_rms_within_one_percent(paper_loop):
    # random-clean over 0-0.5 s at 1/64 and 1/128 ms: the RMS of q - q_M changes by < 0.5 %
    # (RK4 at 1/64 ms is 93 % off the converged 2-4 s nominal-clean RMS). Not asserted: the
    # early peak torque of joint 2 (87.5, 78.7, 74.9 N m at 1/64, 1/128, 1/256 ms) and
    # tau's total variation still converge only about linearly in the step.
    cl, plant, theta0, x0 = paper_loop
    figures = []
    for k in (64, 128):
        tr = simulate.simulate(cl, x0, 0.5, 1e-3 / k, theta0=theta0, backend="driver",
                               output_every=k, progress=False, method="ros2", plant=plant)
        err = tr.q - tr.qM
        figures.append(np.sqrt(np.mean(err**2, axis=0)))
    change = np.abs(figures[1] - figures[0]) / np.abs(figures[1])
    assert change.max() < 0.01, (figures, change)
