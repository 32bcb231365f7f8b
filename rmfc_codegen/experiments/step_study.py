"""The step study of `rmfc paper --step-study` (docs/step-study.md): the paper's scenarios at
the step h, h/2, h/4, ... of one method, and how much each reported figure changes when
the step is halved.

Figures per scenario and joint (`figures`): the RMS of q - q_M per window of
`metrics.WINDOWS` the run gets into, max |tau| over every step (`metrics.max_abs_tau`) and
tau's total variation over every step per second of run (sum_k |tau_k+1 - tau_k| / horizon;
run with tau's statistics, `experiment.Continuous.tau_stats`). The change of a figure from
step h to h/2 is |f(h/2) - f(h)| / |f(h/2)| (`relative_change`): a converged default step is
one where every change is below STUDY_TOLERANCE.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from rmfc_codegen.experiments import presets, runner
from rmfc_codegen.experiments.metrics import max_abs_tau

# Default horizon of the study (s): the paper's first two windows, the early transient
# where the torque peaks and the run's largest share of tau's total variation.
STUDY_HORIZON = 4.0
# Steps of the study: h, h/2, ..., h/2^(STUDY_HALVINGS)
STUDY_HALVINGS = 2
# What "converged" means here: halving the step changes no figure by more than 1 %.
STUDY_TOLERANCE = 0.01


@dataclass(frozen=True)
class StudyRun:
    """One run of the study: scenario, method, step (s), wall time (s) and its figures."""

    scenario: str
    method: str
    step: float
    seconds: float
    figures: dict[str, list[float]]


def figures(result: runner.Result) -> dict[str, list[float]]:
    """The reported figures of one run (module docstring), keyed "rms <window>", "max_tau",
    "tv_tau" (N m/s), each per joint."""
    e, tr = result.experiment, result.trajectory
    out = {f"rms {w}": v for w, v in result.summary["rms"].items() if v is not None}
    out["max_tau"] = [float(v) for v in max_abs_tau(tr)]
    if getattr(tr, "tau_tv", None) is not None:
        out["tv_tau"] = [float(v) / e.horizon for v in tr.tau_tv]
    return out


def relative_change(coarse: Sequence[float], fine: Sequence[float]) -> float:
    """max over joints of |fine - coarse| / |fine| (0 where both are 0)."""
    c, f = np.asarray(coarse, dtype=float), np.asarray(fine, dtype=float)
    with np.errstate(divide="ignore", invalid="ignore"):
        rel = np.where(f == c, 0.0, np.abs(f - c) / np.abs(f))
    return float(rel.max())


def run_study(scenarios: Sequence[str] = presets.SCENARIOS, *,
              step: float = presets.CONVERGED_STEP, method: str = presets.CONVERGED_METHOD,
              horizon: float = STUDY_HORIZON, halvings: int = STUDY_HALVINGS,
              seed: int = presets.DEFAULT_SEED, backend: str | None = None,
              progress: bool = False) -> list[StudyRun]:
    """Every scenario at step / 2^k, k = 0..halvings, with `method`."""
    out = []
    for scenario in scenarios:
        for k in range(halvings + 1):
            h = step / 2**k
            (e,) = presets.paper_experiments((scenario,), horizon=horizon, step=h, seed=seed,
                                             backend=backend, method=method)
            r = runner.run(e, progress)
            out.append(StudyRun(scenario, method, h, r.seconds, figures(r)))
    return out


def change_rows(runs: Sequence[StudyRun]) -> list[tuple[str, str, float, float]]:
    """(scenario, figure, coarse step, relative change to the half step) for each pair of
    consecutive runs of a scenario."""
    rows = []
    for a, b in zip(runs, runs[1:], strict=False):
        if a.scenario != b.scenario:
            continue
        for key, value in a.figures.items():
            if key in b.figures:
                rows.append((a.scenario, key, a.step, relative_change(value, b.figures[key])))
    return rows


def format_study(runs: Sequence[StudyRun]) -> str:
    """The study as a Markdown table: per run its figures (joint 1 / joint 2) and wall time,
    and per figure the relative change when the step is halved."""
    if not runs:
        return ""
    keys = list(runs[0].figures)
    head = "| scenario | method | step (ms) | wall (s) | " + " | ".join(keys) + " |"
    lines = [head, "|" + "---|" * (4 + len(keys))]
    for r in runs:
        cells = [" / ".join(f"{v:.4g}" for v in r.figures.get(k, [])) for k in keys]
        lines.append(f"| {r.scenario} | {r.method} | 1/{1e-3 / r.step:.0f} | {r.seconds:.1f} | "
                     + " | ".join(cells) + " |")
    lines += ["", "| scenario | figure | step h (ms) | change h -> h/2 |", "|---|---|---|---|"]
    for scenario, key, h, change in change_rows(runs):
        mark = "" if change < STUDY_TOLERANCE else " (> 1 %)"
        lines.append(f"| {scenario} | {key} | 1/{1e-3 / h:.0f} | {100 * change:.2f} %{mark} |")
    return "\n".join(lines)
