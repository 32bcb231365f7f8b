"""A campaign: many runs of one base configuration over swept or sampled axes, as plain data.

A spec (TOML, `load_spec`) has three tables:

    [campaign]  name; sampling = "grid" (every combination of the axes' levels, the first
                axis slowest) or "lhs" / "uniform" (`samples` runs drawn with `seed`: a
                seeded Latin hypercube, or independent uniform draws)
    [base]      every parameter of a run (PARAMETERS); what no axis sets
    [axes]      parameter = [levels ...]        a list, swept (grid) or drawn from (random)
                parameter = { range = [a, b] }  the integers a, a+1, ..., b-1
                parameter = { low = x, high = y } a continuous range (lhs / uniform only)

`build_runs` turns a spec into `Run`s in the spec's order, each an `Experiment` validated by
`check_experiment` before anything runs; every message names the field and the bound
(`CampaignError`). A run's key is the sha256 of the canonical JSON of its parameters, the
design model and the plant (`derive.arm_to_mapping`) and the package version: the same spec
gives the same keys, and a finished key is never run again (`campaign_engine`).

A row (`ROW_FIELDS`, `metric_fields`, `flatten_summary`) is the run's parameters, its status,
every metric of its summary (`experiments.metrics`) per window and joint, the total variation
of tau per joint, the wall time, and where its trajectory is stored if kept. Nothing here
imports Dask or pyarrow.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

import derive
import rmfc_codegen
from rmfc_codegen import export
from rmfc_codegen.config import RULE_BASES, Noise, paper_config
from rmfc_codegen.errors import ArmSetupError, CampaignError, ExperimentError
from rmfc_codegen.experiments import presets
from rmfc_codegen.experiments.experiment import (
    THETA0_SOURCES,
    Continuous,
    Experiment,
    Sampled,
    check_experiment,
)
from rmfc_codegen.experiments.metrics import WINDOWS
from rmfc_codegen.experiments.perturb import perturbed_plant
from rmfc_codegen.experiments.setup import load_arm_file, setup_for

SAMPLINGS = ("grid", "lhs", "uniform")
LOOPS = ("continuous", "sampled")
MAX_RUNS = 1_000_000
# parameter -> (kind, default, bound): kind "str", "bool", "int", "float", "choice:<a|b>".
PARAMETERS: dict[str, tuple[str, object, str]] = {
    "arm": ("str", "paper_2link", "a shipped arm name or an arm file"),
    "model": ("str", None, "the design arm (default: the paper's nominal arm for paper_2link, "
                           "else the arm itself)"),
    "loop": ("choice", "continuous", "|".join(LOOPS)),
    "seed": ("int", 0, "[0, 2**32)"),
    "theta0": ("choice", "random", "|".join(THETA0_SOURCES)),
    "noise": ("bool", False, "true or false"),
    "noise_level": ("float", 1.0, "[0, 100]"),
    "sample_rate": ("float", 1000.0, "[1, 1e6] Hz"),
    "step": ("float", None, "(0, 0.01] s"),
    "rule_base": ("choice", "per-joint", "|".join(RULE_BASES)),
    "labels": ("int", 5, "[2, 25]"),
    "horizon": ("float", presets.DEFAULT_HORIZON, "(0, 1e4] s"),
    "offset": ("float", 0.0, "[-1, 1] rad or m"),
    "payload": ("float", 0.0, "[0, 1] x the last link's mass"),
    "mass_scale": ("float", 1.0, "[0.1, 10]"),
}
_RANGES = {"seed": (0, 2**32 - 1), "noise_level": (0.0, 100.0), "sample_rate": (1.0, 1e6),
           "labels": (2, 25), "offset": (-1.0, 1.0), "payload": (0.0, 1.0),
           "mass_scale": (0.1, 10.0)}


@dataclass(frozen=True)
class Axis:
    """One swept parameter: discrete `levels`, or a continuous range [low, high]."""

    name: str
    levels: tuple | None = None
    low: float | None = None
    high: float | None = None


@dataclass(frozen=True)
class CampaignSpec:
    """A validated spec (module docstring)."""

    name: str
    sampling: str
    samples: int | None
    seed: int
    base: Mapping[str, object]
    axes: tuple[Axis, ...]
    source: str = "<mapping>"


@dataclass(frozen=True)
class Run:
    """One run of a campaign: its place in the spec's order, key, parameters, experiment."""

    index: int
    key: str
    params: Mapping[str, object]
    experiment: Experiment


def check_value(name: str, value: object, where: str) -> object:
    """`value` of parameter `name` checked against its kind and bound; returned normalised."""
    kind, _, bound = PARAMETERS[name]
    bad = CampaignError(f"{where}: {value!r} must be {bound}")
    if value is None and PARAMETERS[name][1] is None:
        return None
    if kind == "str":
        if not isinstance(value, str) or not value:
            raise bad
        return value
    if kind == "choice":
        if value not in bound.split("|"):
            raise CampaignError(f"{where}: {value!r} must be one of {', '.join(bound.split('|'))}")
        return value
    if kind == "bool":
        if not isinstance(value, bool):
            raise bad
        return value
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise bad
    if kind == "int" and not (isinstance(value, int) or float(value).is_integer()):
        raise CampaignError(f"{where}: {value!r} must be an integer in {bound}")
    if not math.isfinite(value):
        raise bad
    value = int(value) if kind == "int" else float(value)
    lo_hi = _RANGES.get(name)
    if lo_hi is not None and not lo_hi[0] <= value <= lo_hi[1]:
        raise bad
    if name in ("horizon", "step") and not (value > 0 and value <= (1e4 if name == "horizon"
                                                                    else 0.01)):
        raise bad
    return value


def _table(data: Mapping, key: str, source: str) -> dict:
    got = data.get(key, {})
    if not isinstance(got, Mapping):
        raise CampaignError(f"{source}: [{key}] must be a table, got {got!r}")
    return dict(got)


def _refuse_unknown(table: Mapping, known: object, where: str) -> None:
    unknown = [k for k in table if k not in known]
    if unknown:
        raise CampaignError(f"{where}.{unknown[0]}: unknown field; known: {', '.join(known)}")


def _parse_axis(name: str, value: object, sampling: str) -> Axis:
    where = f"axes.{name}"
    if name not in PARAMETERS or name == "model":
        raise CampaignError(f"{where}: not a parameter that can be swept; known: "
                            f"{', '.join(k for k in PARAMETERS if k != 'model')}")
    if isinstance(value, list):
        if not value:
            raise CampaignError(f"{where}: an empty list of levels; give at least one")
        levels = tuple(check_value(name, v, f"{where}[{i}]") for i, v in enumerate(value))
        if len(set(levels)) != len(levels):
            raise CampaignError(f"{where}: repeated levels {list(value)!r}; each at most once")
        return Axis(name, levels=levels)
    if not isinstance(value, Mapping):
        raise CampaignError(f"{where}: must be a list of levels, {{ range = [a, b] }} or "
                            f"{{ low = x, high = y }}, got {value!r}")
    if set(value) == {"range"}:
        r = value["range"]
        if PARAMETERS[name][0] != "int" or not (isinstance(r, list) and len(r) == 2):
            raise CampaignError(f"{where}.range: [a, b] of integers, for an integer parameter "
                                "(seed, labels) only")
        a, b = (check_value(name, v, f"{where}.range") for v in r)
        if not a < b or b - a > MAX_RUNS:
            raise CampaignError(f"{where}.range: [{a}, {b}] must have a < b <= a + {MAX_RUNS}")
        return Axis(name, levels=tuple(range(a, b)))
    if set(value) == {"low", "high"}:
        if PARAMETERS[name][0] != "float":
            raise CampaignError(f"{where}: {{ low, high }} is for a real parameter; give a list")
        if sampling == "grid":
            raise CampaignError(f"{where}: a {{ low, high }} range needs campaign.sampling = "
                                "'lhs' or 'uniform'; give a list of levels for a grid")
        low = check_value(name, value["low"], f"{where}.low")
        high = check_value(name, value["high"], f"{where}.high")
        if not low < high:
            raise CampaignError(f"{where}: low {low} must be < high {high}")
        return Axis(name, low=low, high=high)
    raise CampaignError(f"{where}: a table must be {{ range = [a, b] }} or "
                        f"{{ low = x, high = y }}, got keys {sorted(value)}")


def parse_spec(data: Mapping, source: str = "<mapping>") -> CampaignSpec:
    """Validate a spec mapping (what tomllib returns): one message naming the field."""
    _refuse_unknown(data, ("campaign", "base", "axes"), source)
    head = _table(data, "campaign", source)
    _refuse_unknown(head, ("name", "sampling", "samples", "seed"), "campaign")
    name = head.get("name", Path(source).stem)
    if not isinstance(name, str) or not name:
        raise CampaignError(f"campaign.name: {name!r} must be a non-empty string")
    sampling = head.get("sampling", "grid")
    if sampling not in SAMPLINGS:
        raise CampaignError(f"campaign.sampling: {sampling!r} must be one of "
                            f"{', '.join(SAMPLINGS)}")
    samples = head.get("samples")
    if sampling == "grid":
        if samples is not None:
            raise CampaignError("campaign.samples: only for sampling = 'lhs' or 'uniform'")
    elif (isinstance(samples, bool) or not isinstance(samples, int)
          or not 1 <= samples <= MAX_RUNS):
        raise CampaignError(f"campaign.samples: {samples!r} must be an integer in "
                            f"[1, {MAX_RUNS}] for sampling = {sampling!r}")
    seed = check_value("seed", head.get("seed", 0), "campaign.seed")
    base_in = _table(data, "base", source)
    _refuse_unknown(base_in, PARAMETERS, "base")
    base = {k: check_value(k, base_in.get(k, d), f"base.{k}")
            for k, (_, d, _) in PARAMETERS.items()}
    axes = tuple(_parse_axis(k, v, sampling) for k, v in _table(data, "axes", source).items())
    if sampling == "grid":
        total = math.prod(len(a.levels) for a in axes)
        if total > MAX_RUNS:
            raise CampaignError(f"axes: the grid has {total:,} runs, at most {MAX_RUNS:,}")
    return CampaignSpec(name, sampling, samples, seed, base, axes, source)


def load_spec(path: str | Path) -> CampaignSpec:
    """Read and validate a spec file."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except OSError as exc:
        raise CampaignError(f"{path}: cannot read the spec ({exc.strerror or exc})") from None
    except tomllib.TOMLDecodeError as exc:
        raise CampaignError(f"{path}: not valid TOML ({exc})") from None
    return parse_spec(data, str(path))


def _draws(spec: CampaignSpec) -> np.ndarray:
    """(samples, axes) numbers in [0, 1): a seeded Latin hypercube or uniform draws."""
    rng = np.random.default_rng(spec.seed)
    n, d = spec.samples, len(spec.axes)
    if spec.sampling == "uniform":
        return rng.random((n, d))
    strata = np.stack([rng.permutation(n) for _ in range(d)], axis=1) if d else np.zeros((n, 0))
    return (strata + rng.random((n, d))) / n


def expand(spec: CampaignSpec) -> list[dict]:
    """Every run's parameters, in the spec's order (grid: first axis slowest)."""
    if spec.sampling == "grid":
        combos = itertools.product(*(a.levels for a in spec.axes))
        return [{**spec.base, **{a.name: v for a, v in zip(spec.axes, combo, strict=True)}}
                for combo in combos]
    out = []
    for row in _draws(spec):
        params = dict(spec.base)
        for axis, u in zip(spec.axes, row, strict=True):
            if axis.levels is not None:
                params[axis.name] = axis.levels[min(int(u * len(axis.levels)),
                                                    len(axis.levels) - 1)]
            else:
                params[axis.name] = float(axis.low + u * (axis.high - axis.low))
        out.append(params)
    return out


def normalised(params: Mapping[str, object]) -> dict:
    """The parameters with those that do not apply to the run's loop set to None (a
    continuous run has no sample rate, a sampled run no RK4 step), so equal runs have equal
    parameters and one key."""
    p = dict(params)
    if p["loop"] == "continuous":
        p["sample_rate"] = None
    else:
        p["step"] = None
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
        ts = 1.0 / p["sample_rate"]
        loop: Continuous | Sampled = Sampled(sample_time=ts)
        noise = replace(noise, period=ts)
    else:
        loop = Continuous(step=p["step"] or default_step)
    config = replace(config, noise=replace(noise, enabled=p["noise"], seed=p["seed"],
                                           low=noise.low * level, high=noise.high * level))
    theta = "-".join(f"{k}={p[k]}" for k in ("seed", "theta0"))
    return Experiment(
        name=f"{p['arm']}-{p['loop']}-{theta}",
        model=model, plant=perturbed_plant(plant, payload=p["payload"],
                                           mass_scale=p["mass_scale"]),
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


def metric_fields(joints: int) -> dict[str, str]:
    """Every metric column of a campaign whose arms have at most `joints` joints."""
    out: dict[str, str] = {}
    per_joint = [f"{k}_{_window(w)}" for k in ("rms", "max_abs") for w in WINDOWS]
    per_joint += ["max_tau", "tau_tv", "min_ghat", "max_abs_error", "rms_second_half"]
    for name in per_joint:
        for j in range(1, joints + 1):
            out[f"{name}_j{j}"] = "float"
    out.update({"theta_in_box": "bool", "finite": "bool", "failed_steps": "int"})
    return out


def columns(runs: list[Run]) -> dict[str, str]:
    """The full row schema (column -> kind) of a list of runs, in order."""
    joints = max((r.experiment.config.n for r in runs), default=1)
    return {**ROW_FIELDS, **PARAM_KINDS, **metric_fields(joints), **TAIL_FIELDS}


def flatten_summary(summary: Mapping[str, object], tau: np.ndarray | None = None) -> dict:
    """The summary.json object as columns of `metric_fields` (None where a window is not
    reached), plus tau's total variation per joint from the trajectory's tau."""
    out: dict[str, object] = {}
    for key, value in summary.items():
        if key == "scenario":
            continue
        if isinstance(value, Mapping):  # per window: {"0-2": [per joint] or None}
            for window, per_joint in value.items():
                if per_joint is not None:
                    for j, v in enumerate(per_joint, 1):
                        out[f"{key}_{_window(window)}_j{j}"] = float(v)
        elif isinstance(value, list | tuple):
            for j, v in enumerate(value, 1):
                out[f"{key}_j{j}"] = float(v)
        else:
            out[key] = value
    if tau is not None:
        for j, v in enumerate(np.abs(np.diff(np.asarray(tau), axis=0)).sum(axis=0), 1):
            out[f"tau_tv_j{j}"] = float(v)
    return out
