"""simulate.py: fixed-step RK4 inside CasADi, noise hold, decimation, determinism, errors."""

from __future__ import annotations

from dataclasses import fields, replace

import numpy as np
import pytest
from scipy.integrate import solve_ivp

import derive
from rmfc_codegen.build import build_closed_loop, initial_state
from rmfc_codegen.config import Adaptation, Labels, Noise, paper_config
from rmfc_codegen.simulate import Trajectory, make_noise_samples, simulate

LABELS3 = Labels(centres=(-1.5, 0.0, 1.5), widths=(1.0, 1.0, 1.0))


@pytest.fixture(scope="module")
def dynamics():
    return derive.derive_dynamics(derive.paper_arm())


def _theta0(cl, seed=0):
    config, rules = cl.controller.config, cl.controller.rules
    ad = config.adaptation
    rng = np.random.default_rng(seed)
    parts = []
    for i in range(config.n):
        parts.append(rng.uniform(-10, 10, rules))
        parts.append(np.clip(rng.uniform(0, 2, rules + 1), ad.omega_min[i], ad.omega_max[i]))
    return np.concatenate(parts)


@pytest.fixture(scope="module")
def paper_loop(dynamics):
    cl = build_closed_loop(paper_config(), dynamics)
    return cl, initial_state(cl, _theta0(cl))


@pytest.fixture(scope="module")
def smooth_loop(dynamics):
    """Small, smooth loop (per-joint K = 3, no dead zone, wide boundary layer, slow enough
    adaptation that theta stays strictly inside its box) for accuracy checks: its rhs has no
    switching or kink along the run, so RK4 shows its order."""
    ad = replace(Adaptation(), d0=(0.0, 0.0), eps=2.0, r_beta=(10.0, 10.0), r_omega=(3e4, 3e4))
    config = replace(paper_config(), labels=(LABELS3,) * 4, rule_base="per-joint", adaptation=ad)
    cl = build_closed_loop(config, dynamics)
    rng = np.random.default_rng(1)
    rules, parts = cl.controller.rules, []
    for lo, hi in zip(ad.omega_min, ad.omega_max, strict=True):
        parts += [rng.uniform(-1, 1, rules), lo + (hi - lo) * rng.uniform(0.3, 0.7, rules + 1)]
    return cl, initial_state(cl, np.concatenate(parts))


def _assert_identical(a: Trajectory, b: Trajectory):
    for f in fields(Trajectory):
        assert np.array_equal(getattr(a, f.name), getattr(b, f.name)), f.name


def test_same_inputs_give_identical_arrays(paper_loop):
    cl, x0 = paper_loop
    noise = make_noise_samples(paper_config(), 0.1)
    a = simulate(cl, x0, 0.1, 1e-3, noise_samples=noise, progress=False)
    b = simulate(cl, x0.copy(), 0.1, 1e-3, noise_samples=noise.copy(), progress=False)
    _assert_identical(a, b)


def test_enabled_noise_defaults_to_the_configs_seeded_samples(smooth_loop, dynamics):
    cl, x0 = smooth_loop
    config = replace(cl.controller.config, noise=replace(Noise(), enabled=True, seed=3))
    noisy = build_closed_loop(config, dynamics)
    default = simulate(noisy, x0, 0.02, 1e-3, progress=False)
    given = simulate(
        noisy, x0, 0.02, 1e-3, noise_samples=make_noise_samples(config, 0.02), progress=False
    )
    silent = simulate(cl, x0, 0.02, 1e-3, progress=False)
    _assert_identical(default, given)
    assert not np.array_equal(default.q, silent.q)


def test_trajectory_shapes_and_sample_times(paper_loop):
    cl, x0 = paper_loop
    traj = simulate(cl, x0, 0.05, 1e-3, output_every=5, progress=False)
    assert traj.t.shape == (11,)
    assert traj.t[-1] == pytest.approx(0.05)
    for name in ("q", "qd", "qM", "qdM", "tau", "ghat", "vartheta"):
        assert getattr(traj, name).shape == (11, 2), name
    assert traj.theta_final.shape == (2502,) and traj.x_final.shape == (2512,)
    np.testing.assert_array_equal(traj.q[0], x0[cl.q])
    np.testing.assert_array_equal(traj.q[-1], traj.x_final[cl.q])
    np.testing.assert_array_equal(traj.theta_final, traj.x_final[cl.theta])


def test_steps_equal_an_independent_rk4_loop(smooth_loop):
    # RK4 written out in NumPy over rhs, noise sample k // 2 held over steps (period 2 steps).
    cl, x0 = smooth_loop
    config = replace(cl.controller.config, noise=replace(Noise(), period=2e-3))
    cl = build_closed_loop(config, derive.derive_dynamics(derive.paper_arm()))
    h, steps = 1e-3, 12
    rng = np.random.default_rng(2)
    noise = rng.uniform(-0.05, 0.05, (6, 4))
    theta0 = x0[cl.theta]

    def f(x, t, nz):
        return np.asarray(cl.rhs(x, t, nz, theta0)).ravel()

    x = x0.copy()
    qs = [x[cl.q]]
    for k in range(steps):
        t, nz = k * h, noise[k // 2]
        k1 = f(x, t, nz)
        k2 = f(x + h / 2 * k1, t + h / 2, nz)
        k3 = f(x + h / 2 * k2, t + h / 2, nz)
        k4 = f(x + h * k3, t + h, nz)
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        qs.append(x[cl.q])
    traj = simulate(cl, x0, steps * h, h, noise_samples=noise, progress=False)
    np.testing.assert_allclose(traj.x_final, x, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(traj.q, np.array(qs), rtol=1e-12, atol=1e-12)


def test_rk4_converges_to_a_tight_tolerance_solution_with_fourth_order(smooth_loop):
    cl, x0 = smooth_loop
    theta0 = x0[cl.theta]
    horizon = 0.2
    exact = solve_ivp(
        lambda t, x: np.asarray(cl.rhs(x, t, np.zeros(4), theta0)).ravel(),
        (0.0, horizon),
        x0,
        method="DOP853",
        rtol=1e-12,
        atol=1e-12,
    ).y[:, -1]
    errors = []
    for h in (4e-3, 2e-3):
        traj = simulate(cl, x0, horizon, h, progress=False)
        assert traj.box_violation_max == 0.0  # no projection kink along the run
        errors.append(np.max(np.abs(traj.x_final - exact)))
    assert errors[1] < 1e-8
    assert 10.0 < errors[0] / errors[1] < 24.0  # 2^4 = 16


def test_output_every_decimates_the_same_steps(paper_loop):
    cl, x0 = paper_loop
    every = simulate(cl, x0, 0.04, 1e-3, progress=False)
    tenth = simulate(cl, x0, 0.04, 1e-3, output_every=10, progress=False)
    for name in ("t", "q", "qd", "qM", "qdM", "tau", "ghat", "vartheta"):
        np.testing.assert_array_equal(getattr(every, name)[::10], getattr(tenth, name), name)
    np.testing.assert_array_equal(every.x_final, tenth.x_final)
    assert every.box_violation_max == tenth.box_violation_max


def test_noise_is_held_over_each_noise_period(smooth_loop, dynamics):
    cl, x0 = smooth_loop
    rng = np.random.default_rng(3)
    samples = rng.uniform(-0.05, 0.05, (10, 4))
    long_period = replace(cl.controller.config, noise=replace(Noise(), period=3e-3))
    held = simulate(
        build_closed_loop(long_period, dynamics),
        x0,
        0.03,
        1e-3,
        noise_samples=samples,
        progress=False,
    )
    repeated = simulate(
        cl, x0, 0.03, 1e-3, noise_samples=np.repeat(samples, 3, axis=0), progress=False
    )
    _assert_identical(held, repeated)


def test_a_run_continues_from_its_final_state(smooth_loop):
    cl, x0 = smooth_loop
    whole = simulate(cl, x0, 0.2, 1e-3, progress=False)
    first = simulate(cl, x0, 0.1, 1e-3, progress=False)
    second = simulate(cl, first.x_final, 0.1, 1e-3, t0=0.1, theta0=x0[cl.theta], progress=False)
    np.testing.assert_allclose(second.x_final, whole.x_final, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(second.t, whole.t[100:], rtol=1e-12)


def test_noise_samples_from_the_config_are_seeded_and_bounded():
    config = paper_config(noise=replace(Noise(), enabled=True, seed=7))
    a = make_noise_samples(config, 0.5)
    b = make_noise_samples(config, 0.5)
    assert a.shape == (500, 4)
    assert np.array_equal(a, b)
    assert a.min() >= config.noise.low and a.max() <= config.noise.high
    other = make_noise_samples(replace(config, noise=replace(config.noise, seed=8)), 0.5)
    assert not np.array_equal(a, other)


def test_progress_bar_run_completes(smooth_loop, capsys):
    cl, x0 = smooth_loop
    traj = simulate(cl, x0, 0.01, 1e-3, progress=True)
    assert traj.t.shape == (11,)


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"x0": "nan"}, "x0"),
        ({"x0": "short"}, "x0"),
        ({"step": 0.0}, "step"),
        ({"step": -1e-3}, "step"),
        ({"step": float("nan")}, "step"),
        ({"horizon": 0.0105}, "horizon"),
        ({"horizon": -1.0}, "horizon"),
        ({"step": 2e-3, "noise_samples": np.zeros((40, 4))}, "noise_period"),  # 1 ms / 2 ms
        ({"output_every": 3}, "output_every"),  # 10 steps
        ({"output_every": 0}, "output_every"),
        ({"noise_samples": np.zeros((3, 4))}, "noise_samples"),
        ({"noise_samples": np.zeros((10, 3))}, "noise_samples"),
        ({"backend": "gpu"}, "backend"),
        ({"theta0": np.zeros(3)}, "theta0"),
    ],
)
def test_bad_arguments_raise_errors_naming_them(smooth_loop, kwargs, name):
    cl, x0 = smooth_loop
    args = {"x0": x0, "horizon": 0.01, "step": 1e-3}
    if kwargs.get("x0") == "nan":
        bad = x0.copy()
        bad[5] = np.nan
        kwargs = {"x0": bad}
    elif kwargs.get("x0") == "short":
        kwargs = {"x0": x0[:-1]}
    args.update(kwargs)
    with pytest.raises(ValueError, match=name):
        simulate(cl, args.pop("x0"), args.pop("horizon"), args.pop("step"), progress=False, **args)


def test_chunk_boundaries_do_not_change_the_result(smooth_loop, monkeypatch):
    import rmfc_codegen.simulate as simulate_module

    cl, x0 = smooth_loop
    rng = np.random.default_rng(4)
    noise = rng.uniform(-0.05, 0.05, (30, 4))
    one_chunk = simulate(cl, x0, 0.03, 1e-3, noise_samples=noise, output_every=3, progress=False)
    monkeypatch.setattr(simulate_module, "CHUNK_STEPS", 7)  # 2 intervals of 3 steps a chunk
    many_chunks = simulate(cl, x0, 0.03, 1e-3, noise_samples=noise, output_every=3, progress=False)
    _assert_identical(one_chunk, many_chunks)


def test_rk4_tau_statistics_leave_the_run_unchanged_and_reduce_every_step(paper_loop):
    # the driver with tau's statistics: the same records and state bit for bit as without;
    # its per-period mean / min / max and total variation against tau at every step of an
    # undecimated run (an independent reduction here)
    cl, x0 = paper_loop
    h, every = 1 / 64000, 16
    plain = simulate(cl, x0, 0.02, h, backend="driver", output_every=every, progress=False)
    stats = simulate(cl, x0, 0.02, h, backend="driver", output_every=every, progress=False,
                     tau_stats=True)
    steps = simulate(cl, x0, 0.02, h, backend="driver", output_every=1, progress=False)
    for name in ("q", "qd", "tau", "ghat", "vartheta", "x_final"):
        assert np.array_equal(getattr(plain, name), getattr(stats, name)), name
    assert plain.box_violation_max == stats.box_violation_max and plain.tau_mean is None
    every_tau = steps.tau[:-1]
    per = every_tau.reshape(-1, every, cl.controller.n)
    np.testing.assert_allclose(stats.tau_mean, per.mean(axis=1), rtol=1e-12, atol=1e-9)
    np.testing.assert_array_equal(stats.tau_min, per.min(axis=1))
    np.testing.assert_array_equal(stats.tau_max, per.max(axis=1))
    tv = np.abs(np.diff(every_tau, axis=0)).sum(axis=0)
    np.testing.assert_allclose(stats.tau_tv, tv, rtol=1e-12)
    with pytest.raises(ValueError, match="driver"):
        simulate(cl, x0, 0.02, h, backend="vm", output_every=every, progress=False,
                 tau_stats=True)
