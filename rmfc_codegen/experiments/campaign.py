"""A campaign: many runs of one base configuration over swept or sampled axes, as plain data.

The spec, its parameters and axes are `experiments.campaign_spec` (re-exported here).
`build_runs` turns a spec into `Run`s in the spec's order, each an `Experiment` validated by
`check_experiment` before anything runs; every message names the field and the bound
(`CampaignError`). A run's key is the sha256 of the canonical JSON of its parameters, the
design model and the plant (`derive.arm_to_mapping`) and the package version: the same spec
gives the same keys, and a finished key is never run again (`campaign_engine`).

A sampled run's devices (`experiment.Sampled`): the controller and the robust term's
discretisation (default the CasADi controller with the implicit step, as `rmfc sampled`),
viscous and Coulomb friction and armature (the same value on every joint), an effort limit
`effort_factor` x the largest torque the design model needs along the reference path
(`reference_torque`; None: the plant arm's own effort fields, where every joint has one),
encoder counts per revolution and a delay in samples.

A row (`ROW_FIELDS`, `metric_fields`, `flatten_summary`) is the run's parameters, its status,
every metric of its summary (`experiments.metrics`) per window and joint, the total variation
of tau per joint, the effort limit applied, the wall time, and where its trajectory is stored
if kept. Nothing here imports Dask or pyarrow.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping
from dataclasses import dataclass, replace

import numpy as np

import derive
import rmfc_codegen
from rmfc_codegen import design, export
from rmfc_codegen.config import Noise, paper_config
from rmfc_codegen.errors import ArmSetupError, CampaignError, ExperimentError
from rmfc_codegen.experiments import presets
from rmfc_codegen.experiments.campaign_spec import (  # noqa: F401 - the spec's API, re-exported
    CONTINUOUS_ONLY,
    LOOPS,
    MAX_RUNS,
    PARAMETERS,
    SAMPLED_ONLY,
    SAMPLINGS,
    Axis,
    CampaignSpec,
    check_value,
    expand,
    load_spec,
    parse_spec,
)
from rmfc_codegen.experiments.experiment import (
    Continuous,
    Experiment,
    Sampled,
    check_experiment,
)
from rmfc_codegen.experiments.metrics import WINDOWS
from rmfc_codegen.experiments.perturb import perturbed_plant
from rmfc_codegen.experiments.setup import load_arm_file, setup_for


@dataclass(frozen=True)
class Run:
    """One run of a campaign: its place in the spec's order, key, parameters, experiment."""

    index: int
    key: str
    params: Mapping[str, object]
    experiment: Experiment


def normalised(params: Mapping[str, object]) -> dict:
    """The parameters with those that do not apply to the run's loop set to None (a
    continuous run has no sample rate nor devices, a sampled run no RK4 step; no noise level
    without noise), so equal runs have equal parameters and one key."""
    p = dict(params)
    for k in (SAMPLED_ONLY if p["loop"] == "continuous" else CONTINUOUS_ONLY):
        p[k] = None
    if not p["noise"]:
        p["noise_level"] = None
    return p


def _canonical(data: object) -> str:
    return json.dumps(data, sort_keys=True, separators=(",", ":"), allow_nan=False)


def run_key(params: Mapping[str, object], experiment: Experiment) -> str:
    """sha256 of the parameters, the design model, the plant and the package version."""
    blob = _canonical({"params": dict(params), "version": rmfc_codegen.__version__,
                       "model": derive.arm_to_mapping(experiment.model),
                       "plant": derive.arm_to_mapping(experiment.plant)})
    return hashlib.sha256(blob.encode()).hexdigest()


def model_key(experiment: Experiment) -> str:
    """What the compiled model of a run depends on: the plant, the configuration, the loop
    kind; runs sharing it share one compiled library (`campaign_engine`'s worker memo)."""
    cfg = replace(experiment.config, noise=Noise())  # noise samples are inputs of the C
    blob = _canonical({"plant": derive.arm_to_mapping(experiment.plant), "config": repr(cfg),
                       "loop": repr(experiment.loop)})
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


class _Designs:
    """Arms and their controller configurations, loaded and designed once per campaign."""

    def __init__(self) -> None:
        self.arms: dict[str, tuple[object, object]] = {}
        self.configs: dict[tuple, tuple[object, float]] = {}
        self.torques: dict[tuple, np.ndarray] = {}
        self.plants: dict[tuple, object] = {}

    def arm(self, spec: str, where: str) -> tuple[object, object]:
        if spec not in self.arms:
            path = derive.arm_path(spec)
            if not path.is_file():
                raise CampaignError(f"{where}: no such file or shipped arm {spec!r}")
            try:
                self.arms[spec] = load_arm_file(path)
            except derive.ArmError as exc:
                raise CampaignError(f"{where} {spec!r}: {exc}") from None
        return self.arms[spec]

    def config(self, model: str, rule_base: str, labels: int) -> tuple[object, float]:
        """(configuration, default RK4 step) of the design arm `model`."""
        key = (model, rule_base, labels)
        if key not in self.configs:
            arm, limits = self.arm(model, "model")
            if export.is_paper_arm(arm):
                if labels != 5:
                    raise CampaignError(f"labels: {labels} for the paper arm, which has the "
                                        "paper's 5 labels per input")
                self.configs[key] = (paper_config(rule_base=rule_base), presets.DEFAULT_STEP)
            else:
                try:
                    s = setup_for(arm, limits, rule_base=rule_base, labels=labels)
                except ArmSetupError as exc:
                    raise CampaignError(f"model {model!r}: {exc}") from None
                self.configs[key] = (s.config, s.step)
        return self.configs[key]

    def plant(self, arm: str, payload: float, mass_scale: float) -> object:
        """The perturbed plant (`perturb.perturbed_plant`), once per campaign."""
        key = (arm, payload, mass_scale)
        if key not in self.plants:
            self.plants[key] = perturbed_plant(self.arm(arm, "arm")[0], payload=payload,
                                               mass_scale=mass_scale)
        return self.plants[key]

    def torque(self, model: str, config: object) -> np.ndarray:
        """`reference_torque` of the design arm `model` under `config`, once per campaign."""
        key = (model, repr(config.reference))
        if key not in self.torques:
            self.torques[key] = reference_torque(self.arm(model, "model")[0], config)
        return self.torques[key]


def reference_torque(model: object, config: object) -> np.ndarray:
    """max_t |tau*_i(t)| per joint: the computed torque tau* = H(q_M) qdd_M + C qd_M + g(q_M)
    of the design model (never the plant) along the reference path of eq. 3 over
    `design.PATH_HORIZON` s (`design.path_facts`, no disturbance). The unit of
    `effort_factor`: gravity alone would be zero on a joint whose axis is vertical (a UR5's
    base), the computed torque is not on any joint the reference moves."""
    path = design.reference_path(config.reference)
    return np.abs(design.path_facts(derive.derive_dynamics(model), path).tau).max(axis=0)


def sampled_loop_of(p: Mapping[str, object], n: int, effort: np.ndarray | None) -> Sampled:
    """The `Sampled` loop of one run's parameters: rate, controller, discretisation, joint
    terms on every joint (None where 0, so a frictionless run is the plain loop), effort
    limits (absolute, from `effort_factor`) and the sensors."""
    def every_joint(name: str) -> tuple[float, ...] | None:
        return (float(p[name]),) * n if p[name] else None

    return Sampled(sample_time=1.0 / p["sample_rate"], controller=p["controller"],
                   discretisation=p["discretisation"],
                   effort=None if effort is None else tuple(float(v) for v in effort),
                   effort_clamp=p["effort_clamp"], quantisation=p["quantisation"],
                   delay=p["delay"], viscous=every_joint("viscous"),
                   coulomb=every_joint("coulomb"), armature=every_joint("armature"))


def experiment_for(params: Mapping[str, object], designs: _Designs) -> Experiment:
    """The Experiment of one run's parameters (not yet checked)."""
    p = params
    model_name = p["model"] or (presets.PAPER_MODEL if p["arm"] == presets.PAPER_PLANT
                                else p["arm"])
    model, _ = designs.arm(model_name, "model")
    plant, _ = designs.arm(p["arm"], "arm")
    if plant.n != model.n:
        raise CampaignError(f"arm {p['arm']!r}: {plant.n} joints, the model {model_name!r} "
                            f"{model.n}: they must be equal")
    config, default_step = designs.config(model_name, p["rule_base"], p["labels"])
    noise, level = config.noise, (p["noise_level"] if p["noise"] else 1.0)
    if p["loop"] == "sampled":
        effort = (None if p["effort_factor"] is None
                  else p["effort_factor"] * designs.torque(model_name, config))
        loop: Continuous | Sampled = sampled_loop_of(p, config.n, effort)
        noise = replace(noise, period=loop.sample_time)
    else:
        loop = Continuous(step=p["step"] or default_step)
    config = replace(config, noise=replace(noise, enabled=p["noise"], seed=p["seed"],
                                           low=noise.low * level, high=noise.high * level))
    theta = "-".join(f"{k}={p[k]}" for k in ("seed", "theta0"))
    return Experiment(
        name=f"{p['arm']}-{p['loop']}-{theta}",
        model=model, plant=designs.plant(p["arm"], p["payload"], p["mass_scale"]),
        config=config, theta0=p["theta0"], loop=loop, horizon=p["horizon"], seed=p["seed"],
        offset=p["offset"])


def build_runs(spec: CampaignSpec, max_runs: int | None = None) -> list[Run]:
    """Every run of the spec in its order (the first `max_runs` only, if given), each
    experiment checked; runs whose parameters coincide after `normalised` appear once."""
    if max_runs is not None and (isinstance(max_runs, bool) or not isinstance(max_runs, int)
                                 or max_runs < 1):
        raise CampaignError(f"--max-runs: {max_runs!r} must be a positive integer")
    designs, runs, seen = _Designs(), [], set()
    for i, raw in enumerate(expand(spec)):
        if max_runs is not None and len(runs) >= max_runs:
            break
        params = normalised(raw)
        e = experiment_for(params, designs)
        try:
            check_experiment(e)
        except ExperimentError as exc:
            shown = ", ".join(f"{k}={v}" for k, v in params.items() if v is not None)
            raise CampaignError(f"run {i} ({shown}): {exc}") from None
        key = run_key(params, e)
        if key not in seen:
            seen.add(key)
            runs.append(Run(len(runs), key, params, e))
    return runs


# --- rows ---------------------------------------------------------------------------------

ROW_FIELDS: dict[str, str] = {  # column -> kind, before the parameters and metrics
    "index": "int", "key": "str", "status": "str", "error": "str",
}
PARAM_KINDS = {k: ("str" if kind in ("str", "choice") else kind)
               for k, (kind, _, _) in PARAMETERS.items()}
TAIL_FIELDS = {"run_seconds": "float", "cpu_seconds": "float", "wall_seconds": "float",
               "worker": "str",
               "cold": "bool", "trajectory": "str", "finished_at": "float"}
STATUSES = ("ok", "error", "nonfinite")


def _window(name: str) -> str:
    return name.replace("-", "_")


LIMIT_USE = {"effort": "float", "velocity": "float", "range": "float", "range_margin": "float",
             "in_range": "bool"}


def metric_fields(joints: int) -> dict[str, str]:
    """Every metric column of a campaign whose arms have at most `joints` joints: the
    continuous and the sampled summary's (`experiments.metrics`), per window and joint."""
    out: dict[str, str] = {}
    per_joint = [f"{k}_{_window(w)}" for k in ("rms", "max_abs") for w in WINDOWS]
    per_joint += ["max_tau", "tau_tv", "min_ghat", "max_abs_error", "rms_second_half",
                  "tau_tv_per_s", "saturation_fraction", "effort_limit"]
    for name in per_joint:
        for j in range(1, joints + 1):
            out[f"{name}_j{j}"] = "float"
    for name, kind in LIMIT_USE.items():  # metrics.limit_use: of the plant arm's limits
        for j in range(1, joints + 1):
            out[f"limit_use_{name}_j{j}"] = kind
    out.update({"theta_in_box": "bool", "finite": "bool", "failed_steps": "int"})
    out.update({f"lyapunov_at_window_end_{_window(w)}": "float" for w in WINDOWS})
    out["lyapunov_max_increase"] = "float"
    return out


def columns(runs: list[Run]) -> dict[str, str]:
    """The full row schema (column -> kind) of a list of runs, in order."""
    joints = max((r.experiment.config.n for r in runs), default=1)
    return {**ROW_FIELDS, **PARAM_KINDS, **metric_fields(joints), **TAIL_FIELDS}


def _scalar(v: object) -> object:
    """A summary number as a column value: bool and None kept, other numbers as float."""
    return v if v is None or isinstance(v, bool) else float(v)


# summary keys that are no metric: the name, and the part of each window the run covers
# (it follows from the horizon, a parameter)
NOT_FLATTENED = ("scenario", "window_bounds")


def flatten_summary(summary: Mapping[str, object], tau: np.ndarray | None = None,
                    effort: np.ndarray | None = None) -> dict:
    """The summary.json object as columns of `metric_fields` (None where a window is not
    reached), plus tau's total variation per joint from the trajectory's tau and the effort
    limit tau was clamped to; without a limit there is no saturation fraction (None)."""
    out: dict[str, object] = {}
    for key, value in summary.items():
        if key in NOT_FLATTENED or (key == "saturation_fraction" and effort is None):
            continue
        if isinstance(value, Mapping):  # per window (or limit): [per joint], a number, None
            for window, per_window in value.items():
                if isinstance(per_window, list | tuple):
                    for j, v in enumerate(per_window, 1):
                        out[f"{key}_{_window(window)}_j{j}"] = _scalar(v)
                elif per_window is not None:
                    out[f"{key}_{_window(window)}"] = _scalar(per_window)
        elif isinstance(value, list | tuple):
            for j, v in enumerate(value, 1):
                out[f"{key}_j{j}"] = _scalar(v)
        else:
            out[key] = value
    if tau is not None:
        for j, v in enumerate(np.abs(np.diff(np.asarray(tau), axis=0)).sum(axis=0), 1):
            out[f"tau_tv_j{j}"] = float(v)
    if effort is not None:
        for j, v in enumerate(np.asarray(effort, dtype=float), 1):
            out[f"effort_limit_j{j}"] = float(v)
    return out
