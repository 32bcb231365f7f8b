"""A campaign spec: its parameters, their bounds, the axes, and the runs' parameters in order.

A spec (TOML, `load_spec`) has three tables:

    [campaign]  name; sampling = "grid" (every combination of the axes' levels, the first
                axis slowest) or "lhs" / "uniform" (`samples` runs drawn with `seed`: a
                seeded Latin hypercube, or independent uniform draws)
    [base]      every parameter of a run (PARAMETERS); what no axis sets
    [axes]      parameter = [levels ...]        a list, swept (grid) or drawn from (random)
                parameter = { range = [a, b] }  the integers a, a+1, ..., b-1
                parameter = { low = x, high = y } a continuous range (lhs / uniform only)

Every value is checked against its kind and bound (`check_value`); a problem is one
`CampaignError` naming the field (`base.delay`, `axes.payload[1]`, `campaign.samples`) and
the bound. Some parameters apply to one loop only (SAMPLED_ONLY: the sample rate and the
devices of a sampled loop; CONTINUOUS_ONLY: the RK4 step): setting one in a campaign none of
whose runs has that loop is refused, and in a campaign of both loops the runs of the other
loop drop it (`campaign.normalised`). `expand` gives every run's parameters in the spec's
order. Nothing here builds an Experiment (`experiments.campaign`).
"""

from __future__ import annotations

import itertools
import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rmfc_codegen.config import RULE_BASES
from rmfc_codegen.errors import CampaignError
from rmfc_codegen.experiments import presets
from rmfc_codegen.experiments.experiment import (
    DISCRETISATIONS,
    MAX_COUNTS,
    MAX_DELAY,
    SAMPLE_TIME_RANGE,
    SAMPLED_CONTROLLERS,
    THETA0_SOURCES,
)

SAMPLINGS = ("grid", "lhs", "uniform")
LOOPS = ("continuous", "sampled")
MAX_RUNS = 1_000_000
# The sampled loop's defaults in a campaign: the implicit (backward Euler) robust term on
# the CasADi controller, the defaults of `rmfc sampled` (cli.sampled.resolve_discretisation);
# `controller = "exported"` runs the same step in the exported C (and its whole loop in C).
DEFAULT_CONTROLLER = "casadi"
DEFAULT_DISCRETISATION = "implicit"
# Bounds of the plant's joint terms (the same value on every joint): far above any arm the
# project ships (the paper arm's joint torques are tens of N m), so they only catch typos.
MAX_VISCOUS = 1e4  # N m s/rad (N s/m)
MAX_COULOMB = 1e4  # N m (N)
MAX_ARMATURE = 1e3  # kg m^2 (kg)
# effort_factor: the limit of joint i is this factor times the largest torque the design
# model needs along the reference path (`campaign.reference_torque`); 0.05 .. 100.
EFFORT_FACTOR_RANGE = (0.05, 100.0)

# parameter -> (kind, default, bound): kind "str", "bool", "int", "float", "choice" (bound
# is then "a|b|..."). A default None means "not set" (the text after it says what applies).
PARAMETERS: dict[str, tuple[str, object, str]] = {
    "arm": ("str", "paper_2link", "a shipped arm name or an arm file"),
    "model": ("str", None, "the design arm (default: the paper's nominal arm for paper_2link, "
                           "else the arm itself)"),
    "loop": ("choice", "continuous", "|".join(LOOPS)),
    "seed": ("int", 0, "[0, 2**32)"),
    "theta0": ("choice", "random", "|".join(THETA0_SOURCES)),
    "noise": ("bool", False, "true or false"),
    "noise_level": ("float", 1.0, "[0, 100]"),
    "sample_rate": ("float", 1000.0, f"[{1 / SAMPLE_TIME_RANGE[1]:g}, "
                                     f"{1 / SAMPLE_TIME_RANGE[0]:g}] Hz"),
    "step": ("float", None, "(0, 0.01] s"),
    "rule_base": ("choice", "per-joint", "|".join(RULE_BASES)),
    "labels": ("int", 5, "[2, 25]"),
    "horizon": ("float", presets.DEFAULT_HORIZON, "(0, 1e4] s"),
    "offset": ("float", 0.0, "[-1, 1] rad or m"),
    "payload": ("float", 0.0, "[0, 1] x the last link's mass"),
    "mass_scale": ("float", 1.0, "[0.1, 10]"),
    # the sampled loop's controller and devices (experiment.Sampled, issue 11)
    "controller": ("choice", DEFAULT_CONTROLLER, "|".join(SAMPLED_CONTROLLERS)),
    "discretisation": ("choice", DEFAULT_DISCRETISATION, "|".join(DISCRETISATIONS)),
    "viscous": ("float", 0.0, f"[0, {MAX_VISCOUS:g}] N m s/rad on every joint"),
    "coulomb": ("float", 0.0, f"[0, {MAX_COULOMB:g}] N m on every joint"),
    "armature": ("float", 0.0, f"[0, {MAX_ARMATURE:g}] kg m^2 on every joint"),
    "effort_factor": ("float", None, f"[{EFFORT_FACTOR_RANGE[0]:g}, {EFFORT_FACTOR_RANGE[1]:g}]"
                                     " x the largest torque of the reference path"),
    "effort_clamp": ("bool", True, "true or false"),
    "quantisation": ("int", None, f"[2, 2**{MAX_COUNTS.bit_length() - 1}] counts per "
                                  "revolution"),
    "delay": ("int", 0, f"[0, {MAX_DELAY}] samples"),
}
_RANGES = {"seed": (0, 2**32 - 1), "noise_level": (0.0, 100.0),
           "sample_rate": (1 / SAMPLE_TIME_RANGE[1], 1 / SAMPLE_TIME_RANGE[0]),
           "labels": (2, 25), "offset": (-1.0, 1.0), "payload": (0.0, 1.0),
           "mass_scale": (0.1, 10.0), "viscous": (0.0, MAX_VISCOUS),
           "coulomb": (0.0, MAX_COULOMB), "armature": (0.0, MAX_ARMATURE),
           "effort_factor": EFFORT_FACTOR_RANGE, "quantisation": (2, MAX_COUNTS),
           "delay": (0, MAX_DELAY)}
_OPEN_BELOW = {"horizon": 1e4, "step": 0.01}  # (0, hi]
SAMPLED_ONLY = ("sample_rate", "controller", "discretisation", "viscous", "coulomb",
                "armature", "effort_factor", "effort_clamp", "quantisation", "delay")
CONTINUOUS_ONLY = ("step",)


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


def check_value(name: str, value: object, where: str) -> object:
    """`value` of parameter `name` checked against its kind and bound; returned normalised."""
    kind, default, bound = PARAMETERS[name]
    bad = CampaignError(f"{where}: {value!r} must be {bound}")
    if value is None and default is None:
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
    if name in _OPEN_BELOW and not 0 < value <= _OPEN_BELOW[name]:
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
                                "(seed, labels, quantisation, delay) only")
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


def _refuse_inapplicable(base_in: Mapping, base: Mapping, axes: tuple[Axis, ...]) -> None:
    """A parameter of one loop set (in [base] or as an axis) where no run has that loop."""
    loop_axis = next((a for a in axes if a.name == "loop"), None)
    loops = set(loop_axis.levels) if loop_axis is not None else {base["loop"]}
    for only, loop in ((SAMPLED_ONLY, "sampled"), (CONTINUOUS_ONLY, "continuous")):
        if loop in loops:
            continue
        for axis in axes:
            if axis.name in only:
                raise CampaignError(f"axes.{axis.name}: applies to loop = '{loop}' only, and "
                                    f"no run of this campaign has that loop")
        for k in only:
            if k in base_in and base[k] != PARAMETERS[k][1]:
                raise CampaignError(f"base.{k}: applies to loop = '{loop}' only, and no run "
                                    "of this campaign has that loop")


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
    _refuse_inapplicable(base_in, base, axes)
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
