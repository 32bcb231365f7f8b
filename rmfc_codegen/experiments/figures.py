"""The figures of a run: Figs. 5-7 of the paper's Section V, and what a control engineer
looks at next: the torque, the adaptation (ghat, vartheta) and one panel per joint.

`figure_names(results)` lists the files `paper_figures` will write (the command checks them
against its output folder before the run), `paper_figures` writes them:
- Fig. 5 (reference outputs of every joint), Fig. 6 (tracking error without measurement
  noise), Fig. 7 (with noise), in the paper's layout ((a) random theta0, (b) nominal-model
  theta0; one panel where a run has only one of them), each error panel on its own scale;
- `torque.png`: tau_i of every run, one panel per joint (N m, or N for a prismatic joint);
- `adaptation.png` (continuous runs): ghat_i and vartheta_i, one row per joint.
`joint_figure`: q_i and q_M,i of every joint, error on a twin axis, with units.
Matplotlib's non-interactive Agg backend: figures are files, never windows.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")  # before pyplot: no display is needed or wanted

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

PAIRS = ((6, "clean", "without"), (7, "noise", "with"))
PAIR_LABELS = {"random": "(a) random $\\theta_0$", "nominal": "(b) nominal-model $\\theta_0$"}


def _joints_phrase(n: int) -> str:
    return "joint 1" if n == 1 else "joints 1 and 2" if n == 2 else f"joints 1-{n}"


def _pair(results: Sequence[Any], kind: str) -> list[tuple[str, Any]]:
    by_name = {r.scenario: r for r in results}
    return [(k, by_name[f"{k}-{kind}"]) for k in ("random", "nominal")
            if f"{k}-{kind}" in by_name]


def _has_adaptation(results: Sequence[Any]) -> bool:
    return any(getattr(r.trajectory, "ghat", None) is not None for r in results)


def figure_names(results_or_names: Sequence[Any], continuous: bool = True) -> list[str]:
    """The files `paper_figures` writes for these runs (Results, or their scenario names and
    whether the loop is continuous)."""
    names = [getattr(r, "scenario", r) for r in results_or_names]
    out = ["fig5_reference.png"]
    for number, kind, _ in PAIRS:
        if any(n in names for n in (f"random-{kind}", f"nominal-{kind}")):
            out.append(f"fig{number}_tracking_{kind}.png")
    out.append("torque.png")
    has = (_has_adaptation(results_or_names) if results_or_names
           and hasattr(results_or_names[0], "trajectory") else continuous)
    if has:
        out.append("adaptation.png")
    return out


def _save(fig: Any, path: Path, dpi: int = 120) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path


def _units(result: Any) -> tuple[list[str], list[str]]:
    """(position unit, force unit) per joint: rad / N m, or m / N for a prismatic joint."""
    kinds = getattr(result.experiment.plant, "joint_types", None) or ()
    n = result.trajectory.q.shape[1]
    prismatic = [i < len(kinds) and kinds[i] == "prismatic" for i in range(n)]
    return ([("m" if p else "rad") for p in prismatic], [("N" if p else "N m") for p in prismatic])


def _grid(n: int, width: float = 7.0, height: float = 1.9) -> tuple[Any, list[Any]]:
    cols = 2 if n > 3 else 1
    rows = math.ceil(n / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(width * cols, height * rows + 0.8),
                             sharex=True, squeeze=False)
    flat = [axes[i % rows, i // rows] for i in range(rows * cols)]
    for ax in flat[n:]:
        ax.set_visible(False)
    for c in range(cols):
        last = min(n, (c + 1) * rows) - 1
        if last >= c * rows:
            flat[last].set_xlabel("t (s)")
    return fig, flat[:n]


def paper_figures(out: Path, results: Sequence[Any]) -> list[Path]:
    """The files of `figure_names(results)` (module docstring)."""
    written = []
    first = results[0].trajectory
    n = first.q.shape[1]
    pos_units, force_units = _units(results[0])
    fig, ax = plt.subplots(figsize=(7, 3.5))
    for j in range(first.qM.shape[1]):
        ax.plot(first.t, first.qM[:, j], label=f"$q_{{M{j + 1}}}$")
    unit = pos_units[0] if len(set(pos_units)) == 1 else "rad or m"
    ax.set(xlabel="t (s)", ylabel=unit, title=f"Fig. 5: reference outputs of {_joints_phrase(n)}")
    ax.grid(alpha=0.3)
    ax.legend(ncol=min(n, 6), fontsize=8)
    written.append(_save(fig, out / "fig5_reference.png"))

    for number, kind, title in PAIRS:
        pair = _pair(results, kind)
        if not pair:
            continue
        fig, axes = plt.subplots(len(pair), 1, figsize=(7, 3 * len(pair) + 0.5), sharex=True,
                                 squeeze=False)
        for ax, (theta0, r) in zip(axes[:, 0], pair, strict=True):
            tr = r.trajectory
            err = tr.q - tr.qM
            for j in range(err.shape[1]):
                ax.plot(tr.t, err[:, j], lw=0.8, label=f"joint {j + 1}")
            limit = float(np.abs(err).max()) or 1e-12  # each panel on its own scale
            ax.set_ylim(-1.05 * limit, 1.05 * limit)
            ax.set(ylabel=f"$q - q_M$ ({unit})", title=PAIR_LABELS[theta0])
            ax.grid(alpha=0.3)
            ax.legend(loc="upper right", ncol=min(n, 3), fontsize=8)
        axes[-1, 0].set_xlabel("t (s)")
        fig.suptitle(f"Fig. {number}: tracking error {title} measurement noise")
        written.append(_save(fig, out / f"fig{number}_tracking_{kind}.png"))

    fig, axes = _grid(n)
    for r in results:
        tr = r.trajectory
        t = np.asarray(tr.t)[: len(tr.tau)]
        for j, ax in enumerate(axes):
            ax.plot(t, tr.tau[:, j], lw=0.6, label=r.scenario)
            limit = getattr(tr, "effort", None)  # a sampled run's clamp (issue 11)
            if limit is not None:
                for sign in (-1, 1):
                    ax.axhline(sign * limit[j], color="k", ls=":", lw=0.8)
    for j, ax in enumerate(axes):
        ax.set_ylabel(f"$\\tau_{{{j + 1}}}$ ({force_units[j]})")
        ax.grid(alpha=0.3)
    axes[0].legend(loc="upper right", fontsize=7)
    fig.suptitle("control torque (eq. 15)")
    written.append(_save(fig, out / "torque.png"))

    if _has_adaptation(results):
        fig, axes = plt.subplots(n, 2, figsize=(11, 1.9 * n + 0.8), sharex=True, squeeze=False)
        for r in results:
            tr = r.trajectory
            if getattr(tr, "ghat", None) is None:
                continue
            for j in range(n):  # (a sampled run's ghat has one row per period)
                axes[j, 0].plot(tr.t[: len(tr.ghat)], tr.ghat[:, j], lw=0.8, label=r.scenario)
                axes[j, 1].plot(tr.t[: len(tr.vartheta)], tr.vartheta[:, j], lw=0.8,
                                label=r.scenario)
        for j in range(n):
            axes[j, 0].set_ylabel(f"$\\hat g_{{{j + 1}}}$")
            axes[j, 1].set_ylabel(f"$\\vartheta_{{{j + 1}}}$")
            for ax in axes[j]:
                ax.grid(alpha=0.3)
        axes[0, 0].set_title("$\\hat g_i$ (eq. 15's divisor)")
        axes[0, 1].set_title("$\\vartheta_i$ (robust term's gain)")
        axes[0, 0].legend(loc="upper right", fontsize=7)
        for ax in axes[-1]:
            ax.set_xlabel("t (s)")
        written.append(_save(fig, out / "adaptation.png"))
    return written


def joint_figure(path: Path, traj: Any, title: str,
                 units: Sequence[str] | None = None) -> Path:
    """q_i and q_M,i over time, one panel per joint, error on a twin axis."""
    n = traj.q.shape[1]
    units = list(units) if units else ["rad"] * n
    fig, axes = _grid(n, height=2.2)
    for i, ax in enumerate(axes):
        ax.plot(traj.t, traj.qM[:, i], "k--", lw=1.0, label="$q_M$")
        ax.plot(traj.t, traj.q[:, i], lw=1.0, label="$q$")
        err = ax.twinx()
        err.plot(traj.t, traj.q[:, i] - traj.qM[:, i], "r", lw=0.6, alpha=0.7)
        err.set_ylabel(f"$q - q_M$ ({units[i]})", color="r", fontsize=8)
        err.tick_params(axis="y", colors="r", labelsize=7)
        ax.set_ylabel(f"joint {i + 1} ({units[i]})", fontsize=8)
        ax.tick_params(labelsize=7)
        ax.grid(alpha=0.3)
        if i == 0:
            ax.legend(loc="upper left", fontsize=7)
    fig.suptitle(f"{title}: joint positions and reference")
    return _save(fig, path, dpi=110)
