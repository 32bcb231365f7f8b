"""The experiments the commands run, as presets of the one `Experiment`.

- `paper_experiments`: the paper's Section V, four scenarios ({random, nominal} theta0 x
  {no noise, noise}) over 0..20 s with the paper's gains, the disturbance of eq. 32 and
  q(0) = q_M(0) (spec Section 7); design model Table I's nominal arm, plant its real arm.
  `seed` draws the random theta0 and the "near" training points of the nominal fit, and
  the measurement noise (config.noise.seed is replaced by it), so one seed fixes a run to
  the byte. Default: CONVERGED_METHOD at CONVERGED_STEP (docs/step-study.md;
  docs/open-parameters.md, "Integration step").
- `arm_experiment`: any arm from its `ArmSetup` (the arm is its own design model and plant).
- `sampled_experiment`: any arm, the exported step once per sample period.
- `centred_arms`: the design model and the plant with their joints measured from where the
  default reference should swing (`design.defaults.design_centres`), for arms whose ranges
  keep 0 near a limit (issue 12).
"""

from __future__ import annotations

import math
from dataclasses import replace

import derive
from derive.arm import shift_joint_zeros
from derive.singular import mass_matrix_problems
from rmfc_codegen import export
from rmfc_codegen.config import RMFCConfig, paper_config
from rmfc_codegen.design.defaults import design_centres
from rmfc_codegen.design.reference import arm_ranges
from rmfc_codegen.errors import ArmSetupError, ExperimentError
from rmfc_codegen.experiments.experiment import (
    Continuous,
    Experiment,
    Sampled,
    check_seed,
    discretisation_of,
    plant_solver_of,
    sliding_time_of,
)
from rmfc_codegen.experiments.perturb import perturbed_plant
from rmfc_codegen.experiments.setup import ArmSetup

SCENARIOS = ("random-clean", "random-noise", "nominal-clean", "nominal-noise")
DEFAULT_HORIZON = 20.0  # s (paper Section V)
DEFAULT_SEED = 0
# RK4's fast step, 1/64 ms: the largest power-of-two fraction of a millisecond at which
# RK4 does not amplify rounding in the random-theta0 runs (x0 moved by one ulp stays within
# 3e-16 rad over 2 s, tests/test_paper.py; at 1/32 ms it grows to 7e-6 from t = 1.3 s). Its
# RMS figures are close, but not its torque: the tanh layer's pole (1e4-8e5 /s) is outside
# RK4's stability interval there, max |tau| comes out 14-115 % high and tau's total variation
# hundreds of times too large (docs/step-study.md). Campaigns run at it
# (experiments/campaign.py reads DEFAULT_STEP).
RK4_FAST_STEP = 1.5625e-5
DEFAULT_STEP = RK4_FAST_STEP
# The converged default of `rmfc paper`: ETD2 (rmfc_codegen.stiff, exponential on the tanh
# layer's plant block, docs/exponential-layer.md) at 1/64 ms. Halving its step changes no
# reported figure (RMS per window, max |tau| and tau's total variation over every step) by
# more than 1 % on the four scenarios, and every figure is within 1 % of classical RK4 at
# 1/256 ms, RK4's own converged step, which costs 4 times as many steps of twice the stages
# (docs/step-study.md, `rmfc paper --step-study`). ROS2 converges the RMS at 1/64 ms but not
# the peak torque or the variation.
CONVERGED_STEP = 1.5625e-5
CONVERGED_METHOD = "etd2"
# RK4's converged step (the reference of the step study and of tests/test_exponential.py)
RK4_CONVERGED_STEP = 3.90625e-6
PAPER_MODEL, PAPER_PLANT = "paper_2link_nominal", "paper_2link"


def check_scenario(scenario: str) -> str:
    """One of SCENARIOS."""
    if scenario not in SCENARIOS:
        raise ExperimentError(f"scenario must be one of {', '.join(SCENARIOS)}; got {scenario!r}")
    return scenario


def scenario_config(config: RMFCConfig, scenario: str, seed: int) -> RMFCConfig:
    """The configuration of one scenario: noise on for '*-noise', off for '*-clean', its
    seed the run's."""
    check_scenario(scenario)
    return replace(
        config, noise=replace(config.noise, enabled=scenario.endswith("-noise"), seed=seed)
    )


def paper_experiments(
    scenarios: tuple[str, ...] = SCENARIOS,
    *,
    config: RMFCConfig | None = None,
    horizon: float = DEFAULT_HORIZON,
    step: float = CONVERGED_STEP,
    seed: int = DEFAULT_SEED,
    backend: str | None = None,
    method: str = CONVERGED_METHOD,
) -> list[Experiment]:
    """The paper's scenarios as experiments (module docstring), with tau's statistics over
    every step (experiment.Continuous.tau_stats)."""
    config = paper_config() if config is None else config
    check_seed(seed)
    if not scenarios:
        raise ExperimentError("no scenario to run")
    model, plant = derive.paper_arm(nominal=True), derive.paper_arm()
    return [
        Experiment(
            name=s, model=model, plant=plant, config=scenario_config(config, s, seed),
            theta0="random" if s.startswith("random") else "nominal",
            loop=Continuous(step=step, backend=backend, method=method, tau_stats=True),
            horizon=horizon, seed=seed, metrics="paper",
        )
        for s in map(check_scenario, scenarios)
    ]


def arm_experiment(setup: ArmSetup, *, horizon: float = DEFAULT_HORIZON,
                   theta0: str = "nominal", seed: int = 0, offset: float = 0.0,
                   backend: str | None = None, method: str = "rk4",
                   plant: object | None = None, payload: float = 0.0,
                   mass_scale: float = 1.0, viscous: tuple[float, ...] | None = None,
                   coulomb: tuple[float, ...] | None = None,
                   armature: tuple[float, ...] | None = None) -> Experiment:
    """A continuous run of an arm's setup, named like the paper's scenarios
    ("<theta0>-<clean|noise>"), with tau's statistics over every step; theta0 "random"
    draws omega over its box (the scale-free reading for any arm), "nominal" fits the arm's
    own model. The plant: `plant` (None: the arm itself) with `perturbed_plant`'s payload in
    kg and mass scale, and joint friction and armature (`perturb.JointTerms`; issue 11)."""
    if theta0 not in ("nominal", "random"):
        raise ExperimentError(f"--theta0 = {theta0!r}: must be one of nominal, random")
    config = setup.config
    check_perturbation(payload, mass_scale)
    base = setup.arm if plant is None else plant
    return Experiment(
        name=f"{theta0}-{'noise' if config.noise.enabled else 'clean'}",
        model=setup.arm, config=config,
        plant=perturbed_plant(base, payload_mass=payload, mass_scale=mass_scale),
        theta0="random-in-box" if theta0 == "random" else "nominal",
        loop=Continuous(step=setup.step, backend=backend, method=method, tau_stats=True,
                        **_terms(viscous, coulomb, armature)),
        horizon=horizon, seed=seed, offset=offset,
        perturbations=perturbation_record(payload, mass_scale),
    )


def simulate_method_step(method: str | None, backend: str | None, arm_step: float, *,
                         step_given: bool) -> tuple[str, float]:
    """`rmfc simulate`'s integrator and step: `method` if given, else CONVERGED_METHOD on
    the backends that run it (driver, vm; the default) and RK4 on the others; an arm's
    default step (`design.default_step`, sized for RK4's robust term) is capped at
    CONVERGED_STEP for CONVERGED_METHOD, where it is converged (docs/step-study.md, "Other
    arms"); a given step is kept."""
    if method is None:
        method = CONVERGED_METHOD if backend in (None, "driver", "vm") else "rk4"
    if method == CONVERGED_METHOD and not step_given:
        return method, min(arm_step, CONVERGED_STEP)
    return method, arm_step


def _terms(viscous: tuple[float, ...] | None, coulomb: tuple[float, ...] | None,
           armature: tuple[float, ...] | None) -> dict:
    """The loop fields of the plant's joint terms, as tuples of floats (None: 0)."""
    return {k: None if v is None else tuple(float(x) for x in v)
            for k, v in (("viscous", viscous), ("coulomb", coulomb), ("armature", armature))}


def default_plant(model: object) -> object:
    """The plant of a run designed on `model` when none is named: the paper's real arm for
    the paper's nominal model (Table I), else the model itself."""
    return derive.paper_arm() if model == derive.paper_arm(nominal=True) else model


def sampled_experiment(arm: object, *, horizon: float = DEFAULT_HORIZON,
                       sample_time: float = export.DEFAULT_SAMPLE_TIME,
                       controller: str = "exported", precision: str = "double",
                       rule_base: str = "grid", theta0: str = "random",
                       seed: int = export.DEFAULT_SEED, noise: bool = False,
                       plant_engine: str = "derive", plant: object | None = None,
                       payload: float = 0.0, mass_scale: float = 1.0,
                       discretisation: str | None = None,
                       effort: tuple[float, ...] | None = None, effort_clamp: bool = True,
                       quantisation: int | None = None, delay: int = 0,
                       viscous: tuple[float, ...] | None = None,
                       coulomb: tuple[float, ...] | None = None,
                       armature: tuple[float, ...] | None = None,
                       vartheta_leak: float = 0.0,
                       omega_min: tuple[float, ...] | None = None,
                       plant_solver: str | None = None,
                       sliding_time: float | None = None) -> Experiment:
    """A sampled-data run designed on `arm` (the design model) with the controller the
    export would embed (`export.config_for`: the paper's numbers for the paper's arm, else
    the arm's own defaults), controlling `plant` (None: `default_plant`) perturbed by a
    `payload` in kg at its last link and a `mass_scale` (`perturb.perturbed_plant`); noise,
    when on, is config.noise with its own seed, held per sample."""
    options = export.validate_options(export.ExportOptions(
        prefix="rmfc_sampled", precision=precision, sample_time=sample_time,
        rule_base=rule_base, seed=seed, theta0=theta0, vartheta_leak=vartheta_leak,
        omega_min=None if omega_min is None else tuple(float(v) for v in omega_min)))
    check_perturbation(payload, mass_scale)
    config = export.config_for(arm, options)
    # the sensor's noise is held per sample: its period is the sample period
    config = replace(config, noise=replace(config.noise, enabled=noise,
                                           period=float(sample_time)))
    name = f"{theta0}-{'noise' if noise else 'clean'}"
    base = default_plant(arm) if plant is None else plant
    perturbations = perturbation_record(payload, mass_scale)
    plant_arm = perturbed_plant(base, payload_mass=payload, mass_scale=mass_scale)
    loop = Sampled(sample_time=float(sample_time), controller=controller, precision=precision,
                   plant_engine=plant_engine, discretisation=discretisation,
                   effort=None if effort is None else tuple(float(v) for v in effort),
                   effort_clamp=effort_clamp, quantisation=quantisation, delay=delay,
                   plant_solver=plant_solver, sliding_time=sliding_time,
                   **_terms(viscous, coulomb, armature))
    return Experiment(name=name, model=arm, plant=plant_arm, config=config, theta0=theta0,
                      loop=loop, horizon=horizon, seed=seed, perturbations=perturbations)


def centred_arms(model: object, plant: object | None = None
                 ) -> tuple[object, object, tuple[float, ...]]:
    """(model, plant, zeros): both arms with joint i measured from zeros[i]
    (`derive.arm.shift_joint_zeros`, exact), zeros from the design model only
    (`design.defaults.design_centres`: the middle of a range that keeps 0 too close to a
    limit, or a side of 0 where two joint axes would align), so that the default reference
    swings inside every range with margin. A run of the pair reports q - zeros; add zeros for
    the arm's own coordinate. `plant` None: the model itself."""
    dynamics, ranges = derive.derive_dynamics(model), arm_ranges(model)
    singular = mass_matrix_problems(model, dynamics, ranges)
    if singular:  # the centres' design inverts H along candidate paths, as setup_for does
        raise ArmSetupError("; ".join(singular))
    zeros = design_centres(dynamics, ranges)
    plant = model if plant is None else plant
    if not any(zeros):
        return model, plant, zeros
    return shift_joint_zeros(model, zeros), shift_joint_zeros(plant, zeros), zeros


def perturbation_record(payload: float, mass_scale: float) -> tuple[tuple[str, float], ...]:
    """`Experiment.perturbations`: the non-neutral ones, by name."""
    return tuple((k, float(v)) for k, v, neutral in (("payload_kg", payload, 0.0),
                                                     ("mass_scale", mass_scale, 1.0))
                 if v != neutral)


def check_perturbation(payload: object, mass_scale: object) -> None:
    """--payload >= 0 kg and --mass-scale > 0, finite: one message each (exit 2)."""
    if not (isinstance(payload, int | float) and math.isfinite(payload) and payload >= 0):
        raise ExperimentError(f"--payload: {payload!r} kg must be a finite number >= 0")
    if not (isinstance(mass_scale, int | float) and math.isfinite(mass_scale)
            and mass_scale > 0):
        raise ExperimentError(f"--mass-scale: {mass_scale!r} must be a finite number > 0")


def describe(experiment: Experiment) -> dict:
    """The run.json fields that say what ran: model, plant, loop, horizon, seed."""
    e = experiment
    loop = ({"loop": "continuous", "step": e.loop.step, "method": e.loop.method,
             "backend": e.loop.backend, "viscous": e.loop.viscous, "coulomb": e.loop.coulomb,
             "armature": e.loop.armature}
            if isinstance(e.loop, Continuous) else
            {"loop": "sampled", "sample_time": e.loop.sample_time,
             "controller": e.loop.controller, "precision": e.loop.precision,
             "plant_engine": e.loop.plant_engine, "plant_solver": plant_solver_of(e.loop),
             "discretisation": discretisation_of(e.loop), "effort": e.loop.effort,
             "sliding_time": sliding_time_of(e.loop, e.config),
             "effort_clamp": e.loop.effort_clamp, "quantisation": e.loop.quantisation,
             "delay": e.loop.delay, "viscous": e.loop.viscous, "coulomb": e.loop.coulomb,
             "armature": e.loop.armature})
    return {"model": e.model.name, "plant": e.plant.name,
            "perturbations": dict(e.perturbations), **loop, "horizon": e.horizon,
            "seed": e.seed, "theta0": e.theta0, "offset": e.offset}
