"""Joint friction and armature in the continuous closed loop (`rmfc simulate --viscous
--coulomb --armature`, issue 11 item 3): the closed loop's plant obeys the friction law,
armature on the first joint of a planar arm is link 1's inertia, and bad input is one
message."""

from __future__ import annotations

import json
from dataclasses import replace

import casadi as ca
import numpy as np
import pytest

import derive
from rmfc_codegen import build, initialise
from rmfc_codegen.cli import main
from rmfc_codegen.config import paper_config
from rmfc_codegen.experiments import perturb, runner
from rmfc_codegen.experiments.experiment import Continuous, Experiment

STEP = 1e-3 / 64
TERMS = perturb.JointTerms(viscous=(3.0, 1.5), coulomb=(2.0, 0.7), armature=(0.4, 0.25))


def test_closed_loop_plant_obeys_the_friction_law():
    """At random closed-loop states, the plant part of the rhs with joint terms satisfies
    (H + diag(armature)) qdd_terms + viscous qd + coulomb tanh(qd / v) = H qdd_plain: the
    torque (control law and disturbance) is the same function of the state in both."""
    config = paper_config()
    dyn = derive.derive_dynamics(derive.paper_arm())
    plain = build.build_closed_loop(config, dyn)
    with_terms = build.build_closed_loop(config, perturb.plant_with_terms(dyn, TERMS))
    theta0 = initialise.random_theta0(config, 0)
    rng = np.random.default_rng(3)
    n = config.n
    for _ in range(5):
        x = build.initial_state(plain, theta0)
        x[: 4 * n] += rng.normal(0.0, 0.5, 4 * n)
        t, noise = 0.37, np.zeros(2 * n)
        a = np.asarray(plain.rhs(x, t, noise, theta0)).ravel()[plain.qd]
        b = np.asarray(with_terms.rhs(x, t, noise, theta0)).ravel()[with_terms.qd]
        q, qd = x[plain.q], x[plain.qd]
        h = np.asarray(ca.evalf(dyn.H(q)))
        friction = (np.asarray(TERMS.viscous) * qd
                    + np.asarray(TERMS.coulomb) * np.tanh(qd / perturb.COULOMB_VELOCITY))
        lhs = (h + np.diag(TERMS.armature)) @ b + friction
        np.testing.assert_allclose(lhs, h @ a, rtol=1e-10, atol=1e-10 * np.abs(h @ a).max())


def _run(plant: object, armature: tuple[float, ...] | None) -> np.ndarray:
    e = Experiment(name="random-clean", model=derive.paper_arm(nominal=True), plant=plant,
                   config=paper_config(), theta0="random",
                   loop=Continuous(step=STEP, backend="vm", armature=armature), horizon=0.05)
    tr = runner.run(e).trajectory
    return np.hstack([np.asarray(tr.q), np.asarray(tr.qd)])


def test_armature_of_the_first_joint_is_link_one_inertia():
    """A planar arm's link-1 inertia about its centre of mass enters H only as H_11, as the
    first joint's reflected rotor inertia does: --armature a 0 runs the loop of the arm
    whose link 1 has inertia I_1 + a (through the whole runner, RK4 in CasADi's VM)."""
    arm, a = derive.paper_arm(), 0.8
    heavier = replace(arm, links=(replace(arm.links[0], inertia=arm.links[0].inertia + a),
                                  *arm.links[1:]))
    by_terms, by_link = _run(arm, (a, 0.0)), _run(heavier, None)
    assert np.abs(by_terms - _run(arm, None)).max() > 1e-7  # the armature moves the loop
    np.testing.assert_allclose(by_terms, by_link, rtol=0, atol=1e-12)


def test_simulate_records_the_joint_terms(tmp_path):
    out = tmp_path / "run"
    assert main(["simulate", "paper_2link_nominal", "--horizon", "0.02", "--backend", "vm",
                 "--theta0", "random", "--viscous", "1", "0.5", "--armature", "0.1", "0",
                 "--quiet", "--out", str(out)]) == 0
    run = json.loads((out / "run.json").read_text())
    assert run["viscous"] == [1.0, 0.5] and run["armature"] == [0.1, 0.0]
    assert run["coulomb"] is None


@pytest.mark.parametrize("argv, field", [
    (["--viscous", "1", "-1"], "--viscous"),
    (["--coulomb", "1"], "--coulomb"),
    (["--armature", "nan", "0"], "--armature"),
    (["--viscous", "1", "1", "--backend", "numpy"], "--backend numpy"),
])
def test_simulate_refuses_bad_joint_terms(tmp_path, capsys, argv, field):
    assert main(["simulate", "paper_2link_nominal", "--horizon", "0.02", "--quiet",
                 "--out", str(tmp_path / "x"), *argv]) == 2
    err = capsys.readouterr().err
    assert field in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
