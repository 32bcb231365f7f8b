"""The report of a campaign: a summary table, the worst runs, and figures (matplotlib, Agg).

From the combined rows (`campaign_engine.combine`, a pyarrow Table):
- `summary_markdown`: runs per status, and per metric (ok runs) n, min, median, 95th
  percentile and max; then the worst runs with their parameters, by the headline metric
  `worst_rms` (the largest RMS of q - q_M over the joints, in the last window the horizon
  reaches: 10-20 s for a 20 s run);
- `distributions.png`: the distribution of each metric family over the campaign, one panel
  per family, one histogram per joint;
- `vs_<axis>.png`: `worst_rms` against each swept axis (each run a dot, the median per level
  a line).
`write_report` writes summary.md, worst_runs.csv and the figures into the campaign folder
(atomically, `experiments.writer`) and returns the table as text for the terminal.
"""

from __future__ import annotations

import csv
import io
import math
import re
from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # before pyplot: no display is needed or wanted

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from rmfc_codegen.experiments.campaign import PARAMETERS  # noqa: E402
from rmfc_codegen.experiments.metrics import WINDOWS  # noqa: E402
from rmfc_codegen.experiments.writer import write_text  # noqa: E402

HEADLINE = "worst_rms"
_JOINT = re.compile(r"^(?P<family>.+)_j(?P<joint>\d+)$")
# the limits a run was given (a parameter scaled by the design), not what it did
_NOT_METRIC_PREFIXES = ("effort_limit_",)
_NOT_METRICS = {"index", "key", "status", "error", "worker", "cold", "trajectory",
                "finished_at", *PARAMETERS}


def worst_rms(row: dict) -> float | None:
    """The largest per-joint RMS of the last window with values (module docstring)."""
    for window in reversed(list(WINDOWS)):
        w = window.replace("-", "_")
        values = [v for k, v in row.items() if k.startswith(f"rms_{w}_j") and v is not None]
        if values:
            return float(max(values))
    return None


def metric_names(rows: Sequence[dict]) -> list[str]:
    """Numeric columns with a value in some row, in column order (parameters excluded)."""
    if not rows:
        return []
    return [k for k in rows[0] if k not in _NOT_METRICS and not k.startswith(_NOT_METRIC_PREFIXES)
            and any(isinstance(r.get(k), int | float) and not isinstance(r.get(k), bool)
                    for r in rows)]


def _values(rows: Sequence[dict], name: str) -> np.ndarray:
    vals = [r.get(name) for r in rows]
    return np.array([float(v) for v in vals if v is not None and not isinstance(v, bool)])


def swept_axes(rows: Sequence[dict]) -> list[str]:
    """Parameters that take more than one value over the rows."""
    return [p for p in PARAMETERS if len({r.get(p) for r in rows} - {None}) > 1]


def _fmt(v: object) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def summary_markdown(rows: Sequence[dict], worst: int = 10) -> str:
    """The summary table and the worst runs (module docstring) as Markdown."""
    rows = [{**r, HEADLINE: worst_rms(r)} for r in rows]
    ok = [r for r in rows if r["status"] == "ok"]
    statuses = {s: sum(r["status"] == s for r in rows) for s in sorted({r["status"] for r in rows})}
    lines = [f"{len(rows)} runs: " + ", ".join(f"{n} {s}" for s, n in statuses.items()), "",
             "| metric | n | min | median | p95 | max |", "|---|---|---|---|---|---|"]
    for name in [HEADLINE] + [m for m in metric_names(ok) if m != HEADLINE]:
        v = _values(ok, name)
        if v.size:
            lines.append(f"| {name} | {v.size} | " + " | ".join(
                _fmt(float(x)) for x in (v.min(), np.median(v), np.percentile(v, 95), v.max()))
                + " |")
    axes = swept_axes(rows) or ["seed"]
    ranked = sorted((r for r in rows if r[HEADLINE] is not None), key=lambda r: -r[HEADLINE])
    failed = [r for r in rows if r["status"] != "ok"]
    lines += ["", f"Worst runs by {HEADLINE} (rad or m):", "",
              "| index | " + " | ".join(axes) + f" | {HEADLINE} | status |",
              "|---" * (len(axes) + 3) + "|"]
    for r in ranked[:worst]:
        lines.append(f"| {r['index']} | " + " | ".join(_fmt(r.get(a)) for a in axes)
                     + f" | {_fmt(r[HEADLINE])} | {r['status']} |")
    if failed:
        lines += ["", "Failed runs:", ""]
        lines += [f"- run {r['index']} ({', '.join(f'{a}={_fmt(r.get(a))}' for a in axes)}): "
                  f"{r['status']}: {r.get('error')}" for r in failed[:worst]]
    return "\n".join(lines) + "\n"


def worst_csv(rows: Sequence[dict], count: int = 50) -> str:
    """The `count` worst runs (every column, the headline first) as CSV text."""
    rows = [{HEADLINE: worst_rms(r), **r} for r in rows]
    ranked = sorted((r for r in rows if r[HEADLINE] is not None), key=lambda r: -r[HEADLINE])
    buf = io.StringIO()
    if rows:
        w = csv.DictWriter(buf, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(ranked[:count])
    return buf.getvalue()


def _families(names: Sequence[str]) -> dict[str, list[str]]:
    out: dict[str, list[str]] = {}
    for name in names:
        m = _JOINT.match(name)
        out.setdefault(m["family"] if m else name, []).append(name)
    return out


def distributions_figure(rows: Sequence[dict], path: Path) -> Path | None:
    """distributions.png (module docstring); None without an ok run."""
    ok = [{**r, HEADLINE: worst_rms(r)} for r in rows if r["status"] == "ok"]
    names = [HEADLINE] + [m for m in metric_names(ok) if m != HEADLINE]
    fams = {k: v for k, v in _families(names).items()
            if any(_values(ok, n).size for n in v) and k != "failed_steps"}
    if not fams:
        return None
    cols = 3
    nrows = math.ceil(len(fams) / cols)
    fig, axs = plt.subplots(nrows, cols, figsize=(4.2 * cols, 2.8 * nrows), squeeze=False)
    for ax, (family, names) in zip(axs.flat, fams.items(), strict=False):
        labelled = 0
        for name in names:
            v = _values(ok, name)
            if v.size:
                m = _JOINT.match(name)
                ax.hist(v, bins=min(30, max(5, v.size // 3)), histtype="step",
                        label=f"joint {m['joint']}" if m else None)
                labelled += m is not None
        ax.set_title(family, fontsize=9)
        ax.set_ylabel("runs", fontsize=8)
        if labelled > 1:
            ax.legend(fontsize=6)
    for ax in list(axs.flat)[len(fams):]:
        ax.set_visible(False)
    fig.suptitle(f"distribution over {len(ok)} ok runs")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def axis_figure(rows: Sequence[dict], axis: str, path: Path) -> Path | None:
    """vs_<axis>.png: the headline metric against one swept axis; None without data."""
    pts = [(r.get(axis), worst_rms(r)) for r in rows if r["status"] == "ok"]
    pts = [(a, v) for a, v in pts if a is not None and v is not None]
    if not pts:
        return None
    levels = sorted({a for a, _ in pts}, key=lambda a: (isinstance(a, str), a))
    numeric = all(isinstance(a, int | float) and not isinstance(a, bool) for a in levels)
    where = {a: (float(a) if numeric else i) for i, a in enumerate(levels)}
    fig, ax = plt.subplots(figsize=(5.5, 3.5))
    x = np.array([where[a] for a, _ in pts])
    y = np.array([v for _, v in pts])
    spread = (0.0 if numeric else 0.08) * np.random.default_rng(0).standard_normal(len(x))
    ax.plot(x + spread, y, ".", alpha=0.5, label="run")
    med = [float(np.median(y[x == where[a]])) for a in levels]
    ax.plot([where[a] for a in levels], med, "-o", color="C3", label="median")
    if not numeric:
        ax.set_xticks(range(len(levels)), [str(a) for a in levels])
    if y.min() > 0 and y.max() / y.min() > 100:
        ax.set_yscale("log")
    ax.set_xlabel(axis)
    ax.set_ylabel(f"{HEADLINE} (rad or m)")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def write_report(out: str | Path, rows: Sequence[dict]) -> tuple[str, list[Path]]:
    """summary.md, worst_runs.csv, distributions.png and vs_<axis>.png into `out`; returns
    (the summary text, the paths written)."""
    out = Path(out)
    text = summary_markdown(rows)
    written = [write_text(out / "summary.md", text), write_text(out / "worst_runs.csv",
                                                                   worst_csv(rows))]
    figs = [distributions_figure(rows, out / "distributions.png")]
    figs += [axis_figure(rows, a, out / f"vs_{a}.png") for a in swept_axes(rows)]
    return text, written + [f for f in figs if f is not None]
