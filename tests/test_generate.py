"""generate.py and the compiled backends: deterministic, warning-free C whose size does not grow
with N, compiled evaluations equal to CasADi's virtual machine, compiled simulation equal to
the VM backend."""

from __future__ import annotations

import re
import shutil
import subprocess
from dataclasses import replace

import casadi as ca
import numpy as np
import pytest

import derive
from rmfc_codegen import backends
from rmfc_codegen import compile as cc
from rmfc_codegen.build import build_closed_loop, initial_state
from rmfc_codegen.config import Labels, paper_config, paper_config_for_joints
from rmfc_codegen.generate import GenerateOptions, generate
from rmfc_codegen.simulate import simulate

LABELS3 = Labels(centres=(-1.5, 0.0, 1.5), widths=(1.0, 1.0, 1.0))


@pytest.fixture(autouse=True)
def _cache(tmp_path, monkeypatch):
    monkeypatch.setenv("RMFC_CACHE_DIR", str(tmp_path / "cache"))


@pytest.fixture(scope="module")
def paper_dynamics():
    return derive.derive_dynamics(derive.paper_arm())


def toy_plant(q, qd, tau, t):
    """A cheap n-joint plant (decoupled pendulums) for n != 2."""
    return (tau - 0.5 * qd - 9.81 * ca.sin(q)) / 5.0


def random_point(cl, rng):
    """A state with theta partly outside its box (so the projection is exercised), t, noise, p."""
    n = cl.controller.n
    x = rng.uniform(-1.5, 1.5, cl.n_x)
    x[cl.theta] = rng.uniform(-1.0, 1.0, cl.n_p) * rng.choice([0.05, 0.5, 5.0], cl.n_p)
    x[cl.theta] += rng.uniform(0.0, 0.2, cl.n_p)  # omega mostly positive
    x[cl.vartheta] = rng.uniform(0, 30, n)
    return x, float(rng.uniform(0, 10)), rng.uniform(-0.05, 0.05, 2 * n), rng.uniform(0, 1, cl.n_p)


def vm(f: ca.Function, *args) -> list[np.ndarray]:
    out = f(*args)
    out = out if isinstance(out, tuple | list) else [out]
    return [np.asarray(o, dtype=float).ravel() for o in out]


def assert_close(a, b, tol=1e-12):
    a, b = np.asarray(a), np.asarray(b)
    scale = max(1.0, float(np.max(np.abs(b))))
    assert np.max(np.abs(a - b)) <= tol * scale, np.max(np.abs(a - b))


def ulp_start(x0):
    """x0 with q_1(0) one ulp up: the loop's own sensitivity to rounding."""
    x1 = np.array(x0, dtype=float)
    x1[0] = np.nextafter(x1[0], np.inf)
    return x1


def assert_within_rounding(tr, ref, nudged, fields, factor=10.0):
    """Each field of trajectory tr within `factor` times the spread that one ulp in q_1(0)
    causes (nudged: the same run from `ulp_start`), plus 1e-12 of its scale: the split
    driver sums the rules in another order, and the closed loop amplifies rounding alike."""
    for field in fields:
        a, b = np.asarray(getattr(tr, field)), np.asarray(getattr(ref, field))
        spread = float(np.max(np.abs(np.asarray(getattr(nudged, field)) - a)))
        scale = max(1.0, float(np.max(np.abs(b))))
        assert np.max(np.abs(a - b)) <= factor * spread + 1e-12 * scale, field


# --- the C text --------------------------------------------------------------------------------


def test_same_input_gives_same_bytes(paper_dynamics):
    a = generate(build_closed_loop(paper_config(), paper_dynamics)).source
    b = generate(build_closed_loop(paper_config(), paper_dynamics)).source
    assert a == b
    c = generate(build_closed_loop(paper_config(), paper_dynamics),
                 GenerateOptions(sample_period=2e-3)).source
    assert c != a  # an option that changes the code changes the bytes


def test_same_bytes_in_another_process():
    import hashlib
    import sys

    script = (
        "import hashlib, derive\n"
        "from rmfc_codegen.build import build_closed_loop\n"
        "from rmfc_codegen.config import paper_config\n"
        "from rmfc_codegen.generate import generate\n"
        "plant = derive.derive_dynamics(derive.paper_arm(), cache=False)\n"
        "m = generate(build_closed_loop(paper_config(), plant))\n"
        "print(hashlib.sha256(m.source.encode()).hexdigest())\n"
    )
    child = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                           check=True)
    # both derive afresh: a derive-cache round trip may reorder a product (see TEAM.md)
    plant = derive.derive_dynamics(derive.paper_arm(), cache=False)
    here = generate(build_closed_loop(paper_config(), plant)).source
    assert child.stdout.strip() == hashlib.sha256(here.encode()).hexdigest()


def test_source_leaks_no_time_path_or_address(paper_dynamics, tmp_path):
    text = generate(build_closed_loop(paper_config(), paper_dynamics)).source
    assert not re.search(r"\b(19|20)\d\d-\d\d-\d\d\b|\d\d:\d\d:\d\d", text)  # dates, times
    assert not re.search(r"0x[0-9a-fA-F]{6,}", text)  # addresses
    for path in ("/tmp", "/home", "/root", "/work", str(tmp_path)):
        assert path not in text
    assert "casadi_zeros" not in text  # the NULL-input table is dropped


def test_size_does_not_grow_with_rules(paper_dynamics):
    small = generate(build_closed_loop(paper_config(labels=(LABELS3,) * 4), paper_dynamics))
    paper = generate(build_closed_loop(paper_config(), paper_dynamics))
    assert paper.layout.n_x > 6 * small.layout.n_x  # N = 625 against N = 81
    assert len(paper.source) < 1.1 * len(small.source)


@pytest.mark.skipif(shutil.which("gcc") is None, reason="needs gcc")
@pytest.mark.parametrize("rule_base", ["grid", "per-joint"])
def test_c99_warning_free(paper_dynamics, tmp_path, rule_base):
    model = generate(build_closed_loop(paper_config(rule_base=rule_base), paper_dynamics))
    src = tmp_path / "model.c"
    src.write_text(model.source)
    proc = subprocess.run(
        ["gcc", "-std=c99", "-Wall", "-Wextra", "-pedantic", "-O1", "-c", str(src),
         "-o", str(tmp_path / "model.o")],
        capture_output=True, text=True,
    )
    assert proc.returncode == 0 and proc.stderr == "", proc.stderr


# --- compiled == virtual machine ---------------------------------------------------------------


@pytest.mark.parametrize(
    ("n", "rule_base", "evaluations"),
    [(1, "grid", 3), (1, "per-joint", 3), (2, "grid", 3), (2, "per-joint", 3),
     (3, "per-joint", 2), (3, "grid", 1)],
)
def test_compiled_equals_vm(paper_dynamics, n, rule_base, evaluations):
    config = paper_config_for_joints(n, rule_base)
    plant = paper_dynamics if n == 2 else toy_plant
    cl = build_closed_loop(config, plant)
    cm = cc.load(generate(cl))
    rng = np.random.default_rng(n + 7 * len(rule_base))
    ctrl = cl.controller
    for _ in range(evaluations):
        x, t, nz, p = random_point(cl, rng)
        (xdot,) = cm.call("rhs", x, t, nz, p)
        assert_close(xdot, vm(cl.rhs, x, t, nz, p)[0])
        (y,) = cm.call("outputs", x, t, nz, p)
        assert_close(y, vm(cl.outputs, x, t, nz, p)[0])
        (bv,) = cm.call("box", x)
        assert_close(bv, vm(cl.box_violation, x)[0])
        xbar = np.concatenate([x[cl.q], x[cl.qd]]) + nz
        args = (xbar, x[cl.qM], x[cl.qdM], x[cl.theta], x[cl.vartheta], t)
        (tau,) = cm.call("control", *args)
        assert_close(tau, vm(ctrl.control, *args)[0])
        assert_close(tau, y[:n])
    if n <= 2:  # the sampled controller step: compiled against the VM of the same Function
        from rmfc_codegen.generate import controller_step_function

        step = controller_step_function(ctrl, config.noise.period, "step")
        state = np.concatenate([x[cl.qM], x[cl.qdM], x[cl.theta], x[cl.vartheta]])
        args = (state, xbar[:n], xbar[n:], t, p)
        nxt, tau = cm.call("controller_step", *args)
        ref = vm(step, *args)
        assert_close(nxt, ref[0])
        assert_close(tau, ref[1])


def test_controller_step_holds_tau_and_steps_the_reference(paper_dynamics):
    cl = build_closed_loop(paper_config(), paper_dynamics)
    cm = cc.load(generate(cl))
    rng = np.random.default_rng(3)
    x, t, nz, p = random_point(cl, rng)
    n = 2
    xbar = np.concatenate([x[cl.q], x[cl.qd]])
    state = np.concatenate([x[cl.qM], x[cl.qdM], x[cl.theta], x[cl.vartheta]])
    nxt, tau = cm.call("controller_step", state, xbar[:n], xbar[n:], t, p)
    (tau_now,) = cm.call("control", xbar, x[cl.qM], x[cl.qdM], x[cl.theta], x[cl.vartheta], t)
    assert_close(tau, tau_now)
    # the reference model is linear in (qM, qdM) plus v(t): RK4 over 1 ms is accurate to ~1e-12
    ref = cl.controller.reference
    h = cl.config.noise.period
    k = [vm(ref, state[:n], state[n:2 * n], t)]
    k.append(vm(ref, state[:n] + h / 2 * k[0][0], state[n:2 * n] + h / 2 * k[0][1], t + h / 2))
    k.append(vm(ref, state[:n] + h / 2 * k[1][0], state[n:2 * n] + h / 2 * k[1][1], t + h / 2))
    k.append(vm(ref, state[:n] + h * k[2][0], state[n:2 * n] + h * k[2][1], t + h))
    qm = state[:n] + h / 6 * (k[0][0] + 2 * k[1][0] + 2 * k[2][0] + k[3][0])
    assert_close(nxt[:n], qm)


# --- compiled simulation == VM simulation ------------------------------------------------------


@pytest.mark.parametrize("rule_base", ["grid", "per-joint"])
def test_compiled_backends_equal_vm(paper_dynamics, rule_base, monkeypatch):
    config = paper_config(rule_base=rule_base)
    cl = build_closed_loop(config, paper_dynamics)
    rng = np.random.default_rng(0)
    theta0 = np.concatenate(
        [np.concatenate([rng.uniform(-10, 10, cl.controller.rules),
                         rng.uniform(0.02, 0.09, cl.controller.rules + 1)]) for _ in range(2)]
    )
    x0 = initial_state(cl, theta0)
    noise = rng.uniform(-0.05, 0.05, (40, 4))  # noise held per 1 ms period, 4 steps each
    def run(loop, backend, start=x0):
        return simulate(loop, start, 0.04, 2.5e-4, noise_samples=noise, output_every=2,
                        backend=backend, progress=False)

    # the driver as generated (rule sums in lanes, `driver.SUM_LANES`) and without the split
    # (rhs / rhs_still, the VM's order of every operation)
    unsplit = replace(cl, rule_blocks=())
    runs = {"vm": run(cl, "vm"), "integrator": run(cl, "integrator"),
            "driver": run(cl, "driver"), "driver-unsplit": run(unsplit, "driver"),
            "driver-nudged": run(cl, "driver", ulp_start(x0))}
    # chunks of 6 steps: a chunk boundary inside an output interval and a noise period
    monkeypatch.setattr(backends, "DRIVER_CHUNK_STEPS", 6)
    runs["driver-chunked"] = run(cl, "driver")
    ref = runs["vm"]
    fields = ("t", "q", "qd", "qM", "qdM", "tau", "ghat", "vartheta", "x_final")
    for b in ("integrator", "driver-unsplit", "driver", "driver-chunked"):
        tr = runs[b]
        for field in fields:
            assert getattr(tr, field).shape == getattr(ref, field).shape, field
            if b != "driver-chunked":
                continue
            # chunks change nothing: the same bits as one call
            assert np.array_equal(getattr(tr, field), getattr(runs["driver"], field)), field
        if b in ("integrator", "driver-unsplit"):
            for field in fields:
                assert_close(getattr(tr, field), getattr(ref, field), 1e-12)
        else:
            assert_within_rounding(tr, ref, runs["driver-nudged"], fields)
        assert tr.box_violation_max == pytest.approx(ref.box_violation_max, abs=1e-9)


def test_driver_survives_functions_that_use_argument_scratch(paper_dynamics):
    """CasADi may use arg[] beyond a function's own inputs as scratch; a box check that calls
    a subfunction (here a mapaccum) writes arg[1], arg[2], where the driver keeps t and the
    noise. The driver must still run the same loop as the VM (it crashed before the fix)."""
    config = paper_config(rule_base="per-joint")
    cl = build_closed_loop(config, paper_dynamics)
    x = ca.MX.sym("x", cl.n_x)
    acc = ca.MX.sym("acc")
    step = ca.Function("step", [acc, ca.MX.sym("v")], [acc])
    chained = step.mapaccum("chain", 3)(cl.box_violation(x), ca.MX.zeros(1, 3))[-1]
    box = ca.Function("box_violation", [x], [chained], ["x"], ["box_violation"])
    assert box.sz_arg() > box.n_in()  # it does use scratch arguments
    scratchy = replace(cl, box_violation=box)
    theta0 = np.concatenate([np.concatenate([np.full(cl.controller.rules, 5.0),
                                             np.full(cl.controller.rules + 1, 0.05)])] * 2)
    # off the reference, so that theta adapts and the driver runs the box check every step
    q0 = np.asarray(config.reference.q0) + 0.3
    x0 = initial_state(cl, theta0, q0=q0)
    runs = {b: simulate(scratchy, x0, 0.02, 2.5e-4, backend=b, progress=False)
            for b in ("vm", "driver")}
    assert runs["vm"].box_violation_max >= 0 and not np.array_equal(
        runs["vm"].theta_final, theta0)  # theta moved: the box check ran
    assert_close(runs["driver"].x_final, runs["vm"].x_final, 1e-12)


def test_integrator_backend_refuses_a_state_it_cannot_set_up():
    class Huge:
        n_x = backends.INTEGRATOR_MAX_STATES + 1

    with pytest.raises(ValueError, match="use backend='driver'"):
        backends.run_integrator(Huge(), None, False)


# --- the gated driver: RK4 passes skipped where the dead zone holds theta still -------------


def _gate_patterns(cl, tr, x0, noise, theta0, steps_per_noise):
    """The (gate_1, ..., gate_n) of every recorded step, from cl.gates at the recorded state
    (the gates read q, qd, qM, qdM and the noise only)."""
    xs = np.tile(x0, (len(tr.t), 1))
    for name in ("q", "qd", "qM", "qdM"):
        xs[:, getattr(cl, name)] = np.asarray(getattr(tr, name))
    rows = [np.asarray(cl.gates(xs[k], tr.t[k], noise[min(k // steps_per_noise, len(noise) - 1)],
                                theta0)).ravel() for k in range(len(tr.t))]
    return {tuple(int(v) for v in r) for r in rows}


@pytest.mark.parametrize("offset", [(0.6, -0.5), (0.3, -0.8)])
def test_gated_driver_equals_vm_as_the_dead_zone_switches(paper_dynamics, offset):
    """Started off the reference, each joint's dead zone switches on and off, one joint at a
    time too: the unsplit driver (full rhs, rhs_still, skipped spans, lazily kept xs) must
    give the VM's values exactly, the split one (rule sums in lanes, the adaptation in C, the
    same skipping) the VM's to the loop's own rounding sensitivity, and those states must
    really occur."""
    cl = build_closed_loop(paper_config(), paper_dynamics)
    rng = np.random.default_rng(3)
    theta0 = np.concatenate([np.concatenate([rng.uniform(-10, 10, cl.controller.rules),
                                             rng.uniform(0.02, 0.06, cl.controller.rules + 1)])
                             for _ in range(2)])
    x0 = initial_state(cl, theta0, q0=np.asarray(cl.config.reference.q0) + np.array(offset))
    h, horizon = 6.25e-5, 0.2
    noise = rng.uniform(-0.02, 0.02, (int(round(horizon / 1e-3)), 4))
    def run(loop, backend, start=x0):
        return simulate(loop, start, horizon, h, noise_samples=noise, output_every=1,
                        backend=backend, progress=False)

    runs = {"vm": run(cl, "vm"), "unsplit": run(replace(cl, rule_blocks=()), "driver"),
            "driver": run(cl, "driver"), "nudged": run(cl, "driver", ulp_start(x0))}
    patterns = _gate_patterns(cl, runs["vm"], x0, noise, theta0, 16)
    assert (0, 0) in patterns and (1, 1) in patterns and {(0, 1), (1, 0)} & patterns
    fields = ("q", "qd", "tau", "ghat", "vartheta", "x_final")
    for field in fields:
        np.testing.assert_array_equal(getattr(runs["unsplit"], field), getattr(runs["vm"], field))
    assert runs["unsplit"].box_violation_max == runs["vm"].box_violation_max
    assert _gate_patterns(cl, runs["driver"], x0, noise, theta0, 16) == patterns
    assert_within_rounding(runs["driver"], runs["vm"], runs["nudged"], fields)
    assert runs["driver"].box_violation_max == pytest.approx(runs["vm"].box_violation_max,
                                                             rel=1e-9, abs=1e-12)


def test_driver_without_gates_runs_the_plain_loop(paper_dynamics):
    """A closed loop that offers no gates gets the plain RK4 loop (no gates function in the
    C), with the VM's values."""
    cl = build_closed_loop(paper_config(rule_base="per-joint"), paper_dynamics)
    plain = replace(cl, gates=None, gated=(), rhs_still=None)
    assert "_gates" not in generate(plain).source and "_gates" in generate(cl).source
    theta0 = np.concatenate([np.concatenate([np.full(cl.controller.rules, 5.0),
                                             np.full(cl.controller.rules + 1, 0.05)])] * 2)
    x0 = initial_state(cl, theta0, q0=np.asarray(cl.config.reference.q0) + 0.3)
    runs = {b: simulate(plain, x0, 0.05, 2.5e-4, backend=b, progress=False)
            for b in ("vm", "driver")}
    assert not np.array_equal(runs["vm"].theta_final, theta0)  # theta moved
    np.testing.assert_array_equal(runs["driver"].x_final, runs["vm"].x_final)


def test_generate_rejects_gates_without_matching_spans(paper_dynamics):
    cl = build_closed_loop(paper_config(rule_base="per-joint"), paper_dynamics)
    with pytest.raises(ValueError, match="gated spans"):
        generate(replace(cl, gated=((10, 20), (15, 30))))
    with pytest.raises(ValueError, match="rhs_still"):
        generate(replace(cl, rhs_still=None))
