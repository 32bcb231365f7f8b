"""The sampled loop of issue 11: the implicit step on the paper arm (model nominal, plant
real), its Lyapunov function, saturation and anti-windup, sensors, delay, the plant
perturbations, and the validation of every new option."""

from __future__ import annotations

import functools
import json

import casadi as ca
import numpy as np
import pytest

import derive
from rmfc_codegen import discrete
from rmfc_codegen.cli import main
from rmfc_codegen.errors import ExperimentError
from rmfc_codegen.experiments import metrics, presets, runner, sensors
from rmfc_codegen.experiments.experiment import check_experiment, sliding_time_of
from rmfc_codegen.experiments.perturb import (
    COULOMB_VELOCITY,
    JointTerms,
    perturbed_plant,
    plant_acceleration,
)

NOMINAL = derive.paper_arm(nominal=True)


@functools.cache
def paper_run(discretisation: str, horizon: float = 4.0, offset_sign: int = 0, **kw):
    e = presets.sampled_experiment(NOMINAL, horizon=horizon, controller="casadi",
                                   rule_base="grid", theta0="nominal",
                                   discretisation=discretisation, **kw)
    if offset_sign:
        e = type(e)(**{**e.__dict__, "offset": 0.05 * offset_sign})
    return runner.run(e)


def test_default_plant_is_the_real_arm_and_theta0_uses_the_model_only():
    e = presets.sampled_experiment(NOMINAL, controller="casadi", theta0="nominal")
    assert e.plant == derive.paper_arm() and e.model == NOMINAL
    assert presets.describe(e)["plant"] == "paper_2link"
    # theta0 "nominal" depends on the design model only: the same whatever the plant
    other = presets.sampled_experiment(NOMINAL, controller="casadi", theta0="nominal",
                                       payload=3.0)
    a, _ = runner.initial_theta(e, derive.derive_dynamics(e.model))
    b, _ = runner.initial_theta(other, derive.derive_dynamics(other.model))
    assert np.array_equal(a, b)
    assert presets.describe(other)["perturbations"] == {"payload_kg": 3.0}


def test_lyapunov_function_decreases_from_an_offset_implicit_1khz():
    """V_e = 1/2 sum e^T P e from q(0) = qM(0) + 0.05 rad: it falls by the end of the first
    window and stays below its start (the discrete-time counterpart of the appendix's
    dV/dt <= 0 outside the residual set)."""
    r = paper_run("implicit", 4.0, 1)
    traj, s = r.trajectory, r.summary
    v = metrics.lyapunov_error_part(r.experiment.config, traj)
    # independent: P from the Lyapunov equation by hand for joint i
    p = []
    for l1, l2 in zip(r.experiment.config.reference.l1, r.experiment.config.reference.l2,
                      strict=True):
        a = np.array([[0, 1], [l1, l2]])
        x = np.linalg.solve(np.kron(np.eye(2), a.T) + np.kron(a.T, np.eye(2)),
                            -10.0 * np.eye(2).ravel())
        p.append(x.reshape(2, 2))
    e0 = np.array([[0.05, 0.0]] * 2)
    assert v[0] == pytest.approx(0.5 * sum(e @ pi @ e for e, pi in zip(e0, p, strict=True)))
    assert s["lyapunov_at_window_end"]["0-2"] < 0.5 * v[0]
    assert v[len(v) // 4:].max() < v[0]
    assert s["finite"] and s["theta_in_box"]


def test_implicit_chatters_less_than_explicit_at_1khz():
    ex, im = paper_run("explicit", 2.0), paper_run("implicit", 2.0)
    assert all(a > 3 * b for a, b in zip(ex.summary["tau_tv_per_s"],
                                         im.summary["tau_tv_per_s"], strict=True))


def test_effort_limit_clamps_and_is_reported():
    r = paper_run("implicit", 1.0, 0, effort=(60.0, 30.0))
    tau = r.trajectory.tau
    assert np.all(np.abs(tau) <= np.array([60.0, 30.0]) * (1 + 1e-15))
    assert max(r.summary["saturation_fraction"]) > 0
    assert r.summary["finite"] and r.summary["theta_in_box"]


def test_quantised_velocity_estimate_and_delay_fifo():
    n, ts, counts = 2, 1e-3, 4096
    q, qd, nz = ca.MX.sym("q", n), ca.MX.sym("qd", n), ca.MX.sym("nz", 2 * n)
    sens = ca.MX.sym("s", sensors.sensor_size(n, counts, 2))
    xbar, meas = sensors.measure(q, qd, nz, sens, counts, ts)
    tau = ca.MX.sym("tau", n)
    applied, fifo = sensors.delayed(tau, sens, counts, 2)
    f = ca.Function("f", [q, qd, nz, sens, tau], [xbar, meas, applied, fifo])
    delta = 2 * np.pi / counts
    q_now, q_prev, qd_prev = np.array([0.1234, -1.0]), np.array([0.12, -1.0]), np.array([1., 2.])
    s0 = np.r_[q_prev, qd_prev, [1, 2], [3, 4]]
    x, m, a, fo = (np.asarray(v).ravel() for v in f(q_now, [9, 9], np.zeros(4), s0, [5, 6]))
    qq = np.round(q_now / delta) * delta
    alpha = ts / (sensors.VELOCITY_FILTER_TIME + ts)
    assert np.allclose(x, np.r_[qq, qd_prev + alpha * ((qq - q_prev) / ts - qd_prev)])
    assert np.allclose(a, [1, 2]) and np.allclose(fo, [3, 4, 5, 6])
    r = paper_run("implicit", 0.5, 0, quantisation=counts, delay=1)
    assert np.all(r.trajectory.tau[0] == 0) and r.summary["finite"]


def test_payload_on_a_urdf_link_moves_mass_and_centre():
    link = derive.arm.FrameLink(joint="revolute", xyz=(0, 0, 0), rpy=(0, 0, 0),
                                axis=(0, 0, 1), mass=2.0, com=(0.5, 0.0, 0.0),
                                inertia=((0.1, 0, 0), (0, 0.1, 0), (0, 0, 0.1)))
    arm = derive.Arm(kind="frames", links=(link,), gravity=(0, 0, -9.81))
    heavy = perturbed_plant(arm, payload_mass=2.0).links[-1]
    assert heavy.mass == 4.0 and heavy.com[0] == pytest.approx(0.25)
    # parallel axis about z: 0.1 + 2 * 0.25^2 + 2 * 0.25^2
    assert heavy.inertia[2][2] == pytest.approx(0.1 + 4 * 0.0625)


@pytest.mark.parametrize("argv, words", [
    (["--sample-time", "2e-5"], "--sample-time"),
    (["--sample-time", "0.02"], "--sample-time"),
    (["--payload", "-1"], "--payload"),
    (["--mass-scale", "0"], "--mass-scale"),
    (["--effort", "10", "-1"], "--effort"),
    (["--effort", "10"], "--effort"),
    (["--quantisation", "1"], "--quantisation"),
    (["--delay", "-1"], "--delay"),
    (["--sliding-time", "-0.001"], "--sliding-time"),
    (["--sliding-time", "2"], "--sliding-time"),
    (["--plant", "planar_3link"], "plant"),
])
def test_bad_sampled_options_are_one_message(argv, words, capsys):
    assert main(["sampled", "paper_2link_nominal", "--horizon", "0.01", *argv]) == 2
    err = capsys.readouterr().err.strip()
    assert words in err and len(err.splitlines()) == 1


def test_check_experiment_refuses_sensors_on_the_exported_controller():
    e = presets.sampled_experiment(NOMINAL, controller="exported", discretisation="explicit",
                                   quantisation=1024)
    with pytest.raises(ExperimentError, match="--quantisation"):
        check_experiment(e)


def test_friction_and_armature_enter_the_plant_dynamics():
    """(H + diag(Ia)) qdd = tau - Fv qd - Fc tanh(qd / v) - C qd - g, against NumPy with the
    derived model's H, C qd, g; no terms: derive's forward dynamics."""
    dyn = derive.derive_dynamics(derive.paper_arm())
    terms = JointTerms(viscous=(1.5, 0.5), coulomb=(2.0, 1.0), armature=(0.3, 0.2))
    q, qd, tau = np.array([0.3, -0.7]), np.array([0.4, -1e-4]), np.array([12.0, -3.0])
    qs, qds, taus = ca.SX.sym("q", 2), ca.SX.sym("qd", 2), ca.SX.sym("tau", 2)
    f = ca.Function("f", [qs, qds, taus], [plant_acceleration(dyn, qs, qds, taus, terms)])
    h = dyn.mass_matrix(q) + np.diag(terms.armature)
    rhs = (tau - np.array(terms.viscous) * qd
           - np.array(terms.coulomb) * np.tanh(qd / COULOMB_VELOCITY)
           - np.asarray(dyn.Cqd(q, qd)).ravel() - dyn.gravity(q))
    assert np.allclose(np.asarray(f(q, qd, tau)).ravel(), np.linalg.solve(h, rhs), rtol=1e-12)
    bare = ca.Function("b", [qs, qds, taus], [plant_acceleration(dyn, qs, qds, taus, None)])
    assert np.allclose(np.asarray(bare(q, qd, tau)).ravel(),
                       dyn.forward_dynamics(q, qd, tau), rtol=1e-12)


@pytest.mark.parametrize("option", ["--viscous", "--coulomb", "--armature"])
def test_bad_friction_is_one_message(option, capsys):
    assert main(["sampled", "paper_2link_nominal", "--horizon", "0.01", option, "1", "-1"]) == 2
    err = capsys.readouterr().err.strip()
    assert option in err and ">= 0" in err and len(err.splitlines()) == 1


def test_sampled_out_writes_the_issue_11_summary_without_nan(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["sampled", "paper_2link_nominal", "--horizon", "0.3", "--effort", "300", "100",
                 "--payload", "0.5", "--out", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())[0]
    for key in ("tau_tv_per_s", "saturation_fraction", "lyapunov_at_window_end",
                "lyapunov_max_increase", "theta_in_box", "finite", "window_bounds"):
        assert key in summary, key
    assert summary["window_bounds"]["0-2"] == [0.0, pytest.approx(0.3)]
    assert summary["window_bounds"]["2-10"] is None and summary["finite"]
    run = json.loads((out / "run.json").read_text())
    assert run["model"] == "paper_2link_nominal" and run["plant"] == "paper_2link"
    assert run["perturbations"] == {"payload_kg": 0.5} and run["discretisation"] == "implicit"
    table = np.loadtxt(out / "results.csv", delimiter=",", skiprows=1)
    assert np.all(np.isfinite(table)) and table.shape[0] == 301
    assert (out / "adaptation.png").exists() and (out / "torque.png").exists()


def test_lag_factor_slows_the_implicit_term_for_delay_and_filter():
    assert discrete.lag_factor(0, 0.0) == 1.0
    assert discrete.lag_factor(1, 0.0) == 3.0  # a = 1/3 < 2 sin(pi / 6) = 1
    assert discrete.lag_factor(0, 2.0) == 3.0  # T_f = 2 ms at 1 kHz
    for d in range(1, 6):  # the deadbeat fraction stays below the delay's stability bound
        for m in (1.0, 3.0):
            bound = 2 * np.sin(np.pi / (2 * (2 * d + 1)))
            assert 1 / discrete.lag_factor(d, 0.0, m) < bound


def test_sliding_time_spreads_the_robust_term_with_noisy_sensors():
    """m = sliding time / Ts samples (never below one); `rmfc sampled` takes
    NOISY_SLIDING_TIME with measurement noise and deadbeat without, unless told."""
    assert discrete.sliding_samples(3e-3, 1e-3) == pytest.approx(3.0)
    assert discrete.sliding_samples(3e-3, 4e-3) == 1.0
    assert discrete.sliding_samples(0.0, 1e-3) == 1.0
    noisy = presets.sampled_experiment(NOMINAL, controller="casadi", noise=True)
    clean = presets.sampled_experiment(NOMINAL, controller="casadi")
    told = presets.sampled_experiment(NOMINAL, controller="casadi", sliding_time=0.01)
    assert sliding_time_of(noisy.loop, noisy.config) == discrete.NOISY_SLIDING_TIME
    assert sliding_time_of(clean.loop, clean.config) == 0.0
    assert sliding_time_of(told.loop, told.config) == 0.01
    assert presets.describe(noisy)["sliding_time"] == discrete.NOISY_SLIDING_TIME


def test_noisy_sliding_time_lowers_the_noise_gain_into_tau():
    """The same noisy 1 kHz run, deadbeat against 3 ms: the torque's total variation falls
    by more than half (the noise's gain into tau is divided by m = 3 in the layer)."""
    runs = [runner.run(presets.sampled_experiment(
        NOMINAL, controller="casadi", theta0="nominal", noise=True, horizon=1.0,
        sliding_time=st)).summary["tau_tv_per_s"] for st in (0.0, 3e-3)]
    assert all(fast < 0.5 * dead for dead, fast in zip(*runs, strict=True))


def test_limit_use_reports_the_clamped_effort():
    """With --effort the summary's effort use is max |tau| / the limit tau was clamped to:
    exactly 1 on a joint that saturated (the paper arm has no effort fields of its own)."""
    from_run = runner.run(check_experiment(presets.sampled_experiment(
        derive.paper_arm(), horizon=0.3, controller="casadi", effort=(60.0, 20.0))))
    use = from_run.summary["limit_use"]["effort"]
    tau = np.asarray(from_run.trajectory.tau)
    np.testing.assert_allclose(use, np.abs(tau).max(axis=0) / np.array([60.0, 20.0]),
                               rtol=1e-15)
    assert max(use) == 1.0
