"""The sampled loop in one C call (`experiments.c_loop`, issue 13) against independent
computations: the Python loop of the same exported step (`export.HostController`) and the
same plant Function called per period, the CVODES plant of `sampled_loop.plant_integrator`
over one period, and the package cache against a fresh `export.export_package`."""

from __future__ import annotations

import numpy as np
import pytest

import derive
from rmfc_codegen import export
from rmfc_codegen.errors import ExperimentError
from rmfc_codegen.experiments import c_loop, presets, runner, sampled_loop
from rmfc_codegen.experiments.perturb import JointTerms

TS = 1e-3
PERIODS = 1500  # 1.5 s at 1 kHz: the joints leave the dead zone, the adaptation runs


@pytest.fixture(scope="module")
def setup():
    """The paper arm's sampled experiment (nominal design model, real plant, per-joint
    rule base), its package from `cached_package` and the C loop of the default RK4 plant."""
    e = presets.sampled_experiment(derive.paper_arm(nominal=True), horizon=PERIODS * TS,
                                   rule_base="per-joint", theta0="random")
    model = derive.derive_dynamics(e.model)
    plant = derive.derive_dynamics(e.plant)
    theta0, _ = runner.initial_theta(e, model)
    options = export.validate_options(export.ExportOptions(
        prefix="rmfc_cl", sample_time=TS, rule_base="per-joint", seed=e.seed, theta0="random"))
    files = c_loop.cached_package(e.model, "paper_2link_nominal.toml", options, theta0)
    fn = c_loop.plant_rk4(plant, e.config, TS)
    loop = c_loop.c_loop_library(files, options.prefix, fn)
    x0 = np.r_[np.asarray(e.config.reference.q0) + 0.05, e.config.reference.qd0]
    return {"e": e, "plant": plant, "theta0": theta0, "options": options, "files": files,
            "fn": fn, "loop": loop, "x0": x0, "n": e.config.n}


def noise_rows(n: int, scale: float = 1e-3, seed: int = 3) -> np.ndarray:
    return scale * np.random.default_rng(seed).standard_normal((PERIODS, 2 * n))


def test_c_loop_is_the_python_loop_bit_for_bit(setup):
    """The same step (HostController), the same plant Function by CasADi's VM, one Python
    call each per period (`sampled_loop.run`), with noise: identical states, torques and
    status codes."""
    s = setup
    noise = noise_rows(s["n"])
    host = export.HostController(s["files"], s["options"].prefix)
    host.init()
    ref = sampled_loop.run(s["fn"], host.as_step_fn(), s["x0"], PERIODS, TS, noise)
    got = c_loop.run_c_loop(s["loop"], s["x0"], PERIODS, TS, noise, keep_saturated=True)
    assert np.max(np.abs(ref.q - s["x0"][:2])) > 1e-3  # the arm moved
    for name in ("t", "q", "qd", "tau", "status"):
        assert np.array_equal(getattr(got, name), getattr(ref, name)), name


def test_float_package_is_the_python_loop_bit_for_bit(setup):
    """A float package: the measurement rounded once to float in C as cffi rounds it for
    HostController, tau widened back to double: the same run, 300 periods."""
    s = setup
    options = export.validate_options(export.ExportOptions(
        prefix="rmfc_clf", precision="float", sample_time=TS, rule_base="per-joint",
        seed=s["e"].seed, theta0="random"))
    files = c_loop.cached_package(s["e"].model, "paper_2link_nominal.toml", options,
                                  s["theta0"])
    loop = c_loop.c_loop_library(files, options.prefix, s["fn"])
    host = export.HostController(files, options.prefix)
    host.init()
    noise = noise_rows(s["n"])[:300]
    ref = sampled_loop.run(s["fn"], host.as_step_fn(), s["x0"], 300, TS, noise)
    got = c_loop.run_c_loop(loop, s["x0"], 300, TS, noise, keep_saturated=True)
    for name in ("q", "qd", "tau", "status"):
        assert np.array_equal(getattr(got, name), getattr(ref, name)), name


def python_devices_loop(host, fn, x0, periods, noise, effort, delay):
    """The loop with the clamp and the delay written out in Python (`sensors.delayed`: a
    FIFO of `delay` torques starting at 0, the oldest applied)."""
    n = x0.size // 2
    host.init()
    step = host.as_step_fn()
    fifo = [np.zeros(n) for _ in range(delay)]
    x, xs, taus, status = x0.copy(), [x0.copy()], [], []
    for k in range(periods):
        t = k * TS
        xbar = x + noise[k]
        code, tau = step(k, t, xbar[:n], xbar[n:])
        tau = np.clip(tau, -effort, effort)
        if delay:
            fifo.append(tau)
            tau = fifo.pop(0)
        x = np.asarray(fn(x, np.r_[tau, t])).ravel()
        xs.append(x)
        taus.append(tau)
        status.append(code)
    return np.array(xs), np.array(taus), np.array(status)


@pytest.mark.parametrize("delay", [1, 3])
def test_clamp_and_delay_are_the_python_loop(setup, delay):
    """Effort clamp and computation delay: the same as the loop written out in Python."""
    s = setup
    noise = noise_rows(s["n"], seed=delay)
    host = export.HostController(s["files"], s["options"].prefix)
    free = c_loop.run_c_loop(s["loop"], s["x0"], PERIODS, TS, noise)
    effort = 0.5 * np.max(np.abs(free.tau), axis=0)  # so that both joints clamp
    xs, taus, status = python_devices_loop(host, s["fn"], s["x0"], PERIODS, noise, effort,
                                           delay)
    got = c_loop.run_c_loop(s["loop"], s["x0"], PERIODS, TS, noise, effort=effort,
                            delay=delay, keep_saturated=True)
    assert np.all(np.max(np.abs(taus), axis=0) == effort)  # the clamp acted on each joint
    assert np.all(got.tau[:delay] == 0.0)
    assert np.array_equal(np.c_[got.q, got.qd], xs)
    assert np.array_equal(got.tau, taus)
    assert np.array_equal(got.status, status)


def test_noise_row_k_acts_from_period_k(setup):
    """One nonzero noise row k0: the torques before k0 are the noise-free run's exactly, the
    torque of period k0 differs (the row is the measurement of sample k0, not k0 +- 1)."""
    s = setup
    k0 = 700
    noise = np.zeros((PERIODS, 2 * s["n"]))
    noise[k0] = 1e-4
    clean = c_loop.run_c_loop(s["loop"], s["x0"], PERIODS, TS)
    hit = c_loop.run_c_loop(s["loop"], s["x0"], PERIODS, TS, noise)
    assert np.array_equal(hit.tau[:k0], clean.tau[:k0])
    assert np.array_equal(hit.q[: k0 + 1], clean.q[: k0 + 1])
    assert np.all(hit.tau[k0] != clean.tau[k0])


@pytest.mark.parametrize("terms", [None, JointTerms((1.5, 0.5), (0.2, 0.1), (0.3, 0.2))],
                         ids=["rigid", "friction-armature"])
def test_rk4_plant_is_the_cvodes_plant_over_one_period(setup, terms):
    """From random states, torques and times, one period of `plant_rk4` (default substeps)
    against CVODES (`plant_integrator`, reltol PLANT_RELTOL, abstol PLANT_ABSTOL): within
    ten times CVODES's own error bound reltol |x| + abstol."""
    s = setup
    n, config = s["n"], s["e"].config
    rk4 = c_loop.plant_rk4(s["plant"], config, TS, terms=terms)
    cvodes = sampled_loop.plant_integrator(s["plant"], config, TS, terms)
    rng = np.random.default_rng(11)
    for _ in range(40):
        x = np.r_[rng.uniform(-np.pi, np.pi, n), rng.uniform(-5.0, 5.0, n)]
        p = np.r_[rng.uniform(-200.0, 200.0, n), rng.uniform(0.0, 20.0)]
        a, b = np.asarray(rk4(x, p)).ravel(), np.asarray(cvodes(x, p)).ravel()
        bound = sampled_loop.PLANT_RELTOL * np.abs(b) + sampled_loop.PLANT_ABSTOL
        assert np.all(np.abs(a - b) <= 10.0 * bound), (x, p, np.abs(a - b) / bound)


def _count_calls(monkeypatch, module: object, name: str) -> list:
    """`module.name` wrapped to record its calls (the returned list) and then run."""
    calls, real = [], getattr(module, name)

    def counted(*args):
        calls.append(args)
        return real(*args)

    monkeypatch.setattr(module, name, counted)
    return calls


def test_package_cache_returns_the_same_bytes_once_generated(setup, tmp_path, monkeypatch):
    """A miss generates through `export.export_package` once, the bytes of an independent
    generation (the fixture's, another cache); later calls read the entry back byte for
    byte and do not generate; a different theta0 (1 ulp) is a new key; a damaged entry is
    a miss, never read."""
    s = setup
    calls = _count_calls(monkeypatch, export, "export_package")
    args = (s["e"].model, "paper_2link_nominal.toml", s["options"], s["theta0"])
    first = c_loop.cached_package(*args, cache=tmp_path)
    again = c_loop.cached_package(*args, cache=tmp_path)
    assert len(calls) == 1
    assert {k: v.encode() for k, v in again.items()} == {
        k: v.encode() for k, v in s["files"].items()} == {k: v.encode() for k, v in first.items()}
    theta1 = np.nextafter(s["theta0"], np.inf)
    assert c_loop.package_key(*args) != c_loop.package_key(*args[:3], theta1)
    (entry,) = tmp_path.glob("*.json")
    entry.write_text(entry.read_text()[:-10])
    monkeypatch.setattr(export, "export_package", lambda *a: {"regenerated": "yes"})
    assert c_loop.cached_package(*args, cache=tmp_path) == {"regenerated": "yes"}


def test_plant_cache_is_the_generated_plant_once(setup, tmp_path, monkeypatch):
    """`cached_plant_source` is `plant_source(plant_rk4(...))` to the byte, generated on a
    miss only; another substep count or friction term is another key."""
    s = setup
    calls = _count_calls(monkeypatch, c_loop, "plant_rk4")
    args = (s["plant"], s["e"].config, TS)
    first = c_loop.cached_plant_source(*args, cache=tmp_path)
    again = c_loop.cached_plant_source(*args, cache=tmp_path)
    assert len(calls) == 1
    assert again == first == c_loop.plant_source(s["fn"])
    terms = JointTerms((0.1, 0.1), (0.0, 0.0), (0.0, 0.0))
    keys = {c_loop.plant_key(*args, c_loop.PLANT_RK4_SUBSTEPS, None),
            c_loop.plant_key(*args, c_loop.PLANT_RK4_SUBSTEPS + 1, None),
            c_loop.plant_key(*args, c_loop.PLANT_RK4_SUBSTEPS, terms)}
    assert len(keys) == 3


def test_bad_input_names_the_option(setup):
    s = setup
    loop, x0 = s["loop"], s["x0"]
    for kwargs, option in (({"quantisation": 4096}, "--quantisation"),
                           ({"delay": -1}, "--delay"),
                           ({"effort": (1.0,)}, "--effort"),
                           ({"noise": np.zeros((3, 4))}, "noise")):
        with pytest.raises(ExperimentError, match=option):
            c_loop.run_c_loop(loop, x0, 10, TS, **kwargs)
    with pytest.raises(ExperimentError, match="--sample-time"):
        c_loop.run_c_loop(loop, x0, 10, 2e-3)
    with pytest.raises(ExperimentError, match="--plant-substeps"):
        c_loop.plant_rk4(s["plant"], s["e"].config, TS, substeps=0)
