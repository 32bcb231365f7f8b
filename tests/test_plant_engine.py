"""The Pinocchio plant engine of the sampled loop (`--plant-engine pinocchio`) agrees with
derive's CVODES plant on an unperturbed arm: the same torque sequence from the same state
gives the same trajectory."""

from __future__ import annotations

import numpy as np
import pytest

import derive
from rmfc_codegen.experiments import presets, runner
from rmfc_codegen.experiments.experiment import ExperimentError, check_experiment
from rmfc_codegen.experiments.sampled_loop import pinocchio_plant, plant_integrator
from tests.conftest import require

require("pinocchio")
PERIODS = 300
TS = 1e-3
SWING = 0.05  # torque swing about the holding torque, as a fraction of max |g(x0)|
AGREE = 1e-4  # relative agreement of the two engines over PERIODS periods


@pytest.mark.parametrize("name", ["paper_2link", "ur5_like"])
def test_engines_agree_on_an_unperturbed_arm(name: str) -> None:
    arm = derive.shipped_arm(name)
    dyn = derive.derive_dynamics(arm)
    config = presets.sampled_experiment(arm, horizon=1.0, rule_base="per-joint").config
    engines = [plant_integrator(dyn, config, TS), pinocchio_plant(dyn, config, TS)]
    rng = np.random.default_rng(4)
    x0 = np.r_[rng.uniform(-1, 1, arm.n), np.zeros(arm.n)]
    g0 = dyn.gravity(x0[:arm.n])
    swing = SWING * max(1.0, float(np.abs(g0).max()))
    states = []
    for plant in engines:
        x = x0.copy()
        for k in range(PERIODS):  # gravity held at x0 plus a swing: the arm moves a lot
            tau = g0 + swing * np.sin(3.0 * k * TS + np.arange(arm.n))
            x = np.asarray(plant(x, np.r_[tau, k * TS])).ravel()
        states.append(x)
    moved = np.abs(states[0] - x0).max()
    assert moved > 1e-2
    # CVODES runs at reltol 1e-8 (sampled_loop.PLANT_RELTOL); RK4 at 0.1 ms is converged to
    # ~1e-15 on these arms, so the bound is CVODES's accumulated error.
    assert np.abs(states[0] - states[1]).max() < AGREE * moved


def test_casadi_controller_closes_the_loop_on_either_engine() -> None:
    # the Pinocchio step enters the CasADi controller's folded period as a Callback; the
    # two closed loops then differ only by the plants' integration error
    arm = derive.shipped_arm("paper_2link_nominal")
    runs = [runner.run(check_experiment(presets.sampled_experiment(
        arm, horizon=0.3, controller="casadi", rule_base="per-joint", theta0="nominal",
        plant_engine=engine))).trajectory for engine in ("derive", "pinocchio")]
    moved = np.abs(runs[0].q - runs[0].q[0]).max()
    assert moved > 1e-2 and np.all(np.isfinite(runs[1].q))
    assert np.abs(runs[0].q - runs[1].q).max() < AGREE * moved


def test_pinocchio_engine_refuses_friction() -> None:
    arm = derive.shipped_arm("paper_2link")
    with pytest.raises(ExperimentError, match="--plant-engine pinocchio: joint friction"):
        check_experiment(presets.sampled_experiment(arm, horizon=0.1, controller="casadi",
                                                    plant_engine="pinocchio",
                                                    viscous=(1.0, 1.0)))
