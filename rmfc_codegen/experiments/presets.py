"""The experiments the commands run, as presets of the one `Experiment`.

- `paper_experiments`: the paper's Section V, four scenarios ({random, nominal} theta0 x
  {no noise, noise}) over 0..20 s with the paper's gains, the disturbance of eq. 32 and
  q(0) = q_M(0) (spec Section 7); design model Table I's nominal arm, plant its real arm.
  `seed` draws the random theta0 and the "near" training points of the nominal fit, and
  the measurement noise (config.noise.seed is replaced by it), so one seed fixes a run to
  the byte. Default step DEFAULT_STEP (docs/open-parameters.md, "Integration step").
- `arm_experiment`: any arm from its `ArmSetup` (the arm is its own design model and plant).
- `sampled_experiment`: any arm, the exported step once per sample period.
"""

from __future__ import annotations

from dataclasses import replace

import derive
from rmfc_codegen import export
from rmfc_codegen.config import RMFCConfig, paper_config
from rmfc_codegen.errors import ExperimentError
from rmfc_codegen.experiments.experiment import Continuous, Experiment, Sampled, check_seed
from rmfc_codegen.experiments.setup import ArmSetup

SCENARIOS = ("random-clean", "random-noise", "nominal-clean", "nominal-noise")
DEFAULT_HORIZON = 20.0  # s (paper Section V)
DEFAULT_SEED = 0
# The default RK4 step, 1/64 ms: the largest power-of-two fraction of a millisecond at which
# RK4 does not amplify rounding in the random-theta0 runs (x0 moved by one ulp stays within
# 3e-16 rad over 20 s, with and without noise; at 1/32 ms it grows to 7e-6 from t = 1.3 s:
# RK4's stability bound crossed in the stiff tanh layer), and halving it changes every RMS
# figure above ~3 mrad by < 5 % (docs/open-parameters.md, "Integration step").
DEFAULT_STEP = 1.5625e-5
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
    step: float = DEFAULT_STEP,
    seed: int = DEFAULT_SEED,
    backend: str | None = None,
) -> list[Experiment]:
    """The paper's scenarios as experiments (module docstring)."""
    config = paper_config() if config is None else config
    check_seed(seed)
    if not scenarios:
        raise ExperimentError("no scenario to run")
    model, plant = derive.paper_arm(nominal=True), derive.paper_arm()
    return [
        Experiment(
            name=s, model=model, plant=plant, config=scenario_config(config, s, seed),
            theta0="random" if s.startswith("random") else "nominal",
            loop=Continuous(step=step, backend=backend), horizon=horizon, seed=seed,
            metrics="paper",
        )
        for s in map(check_scenario, scenarios)
    ]


def arm_experiment(setup: ArmSetup, *, horizon: float = DEFAULT_HORIZON,
                   theta0: str = "nominal", seed: int = 0, offset: float = 0.0,
                   backend: str | None = None) -> Experiment:
    """A continuous run of an arm's setup, named like the paper's scenarios
    ("<theta0>-<clean|noise>"); theta0 "random" draws omega over its box (the scale-free
    reading for any arm), "nominal" fits the arm's own model."""
    if theta0 not in ("nominal", "random"):
        raise ExperimentError(f"--theta0 = {theta0!r}: must be one of nominal, random")
    config = setup.config
    return Experiment(
        name=f"{theta0}-{'noise' if config.noise.enabled else 'clean'}",
        model=setup.arm, plant=setup.arm, config=config,
        theta0="random-in-box" if theta0 == "random" else "nominal",
        loop=Continuous(step=setup.step, backend=backend), horizon=horizon, seed=seed,
        offset=offset,
    )


def sampled_experiment(arm: object, *, horizon: float = DEFAULT_HORIZON,
                       sample_time: float = export.DEFAULT_SAMPLE_TIME,
                       controller: str = "exported", precision: str = "double",
                       rule_base: str = "grid", theta0: str = "random",
                       seed: int = export.DEFAULT_SEED, noise: bool = False) -> Experiment:
    """A sampled-data run of `arm` with the controller the export would embed
    (`export.config_for`: the paper's numbers for the paper's arm, else the arm's own
    defaults); noise, when on, is config.noise with its own seed, held per sample."""
    options = export.validate_options(export.ExportOptions(
        prefix="rmfc_sampled", precision=precision, sample_time=sample_time,
        rule_base=rule_base, seed=seed, theta0=theta0))
    config = export.config_for(arm, options)
    config = replace(config, noise=replace(config.noise, enabled=noise))
    name = f"{theta0}-{'noise' if noise else 'clean'}"
    return Experiment(name=name, model=arm, plant=arm, config=config, theta0=theta0,
                      loop=Sampled(sample_time=float(sample_time), controller=controller,
                                   precision=precision),
                      horizon=horizon, seed=seed)


def describe(experiment: Experiment) -> dict:
    """The run.json fields that say what ran: model, plant, loop, horizon, seed."""
    e = experiment
    loop = ({"loop": "continuous", "step": e.loop.step, "backend": e.loop.backend}
            if isinstance(e.loop, Continuous) else
            {"loop": "sampled", "sample_time": e.loop.sample_time,
             "controller": e.loop.controller, "precision": e.loop.precision})
    return {"model": e.model.name, "plant": e.plant.name, **loop, "horizon": e.horizon,
            "seed": e.seed, "theta0": e.theta0, "offset": e.offset}
