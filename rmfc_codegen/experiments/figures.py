"""The figures of a run: Figs. 5-7 of the paper's Section V and one panel per joint.

`paper_figures`: Fig. 5 (reference outputs), Fig. 6 (tracking error without measurement
noise), Fig. 7 (with noise), in the paper's layout ((a) random theta0, (b) nominal-model
theta0). `joint_figure`: q_i and q_M,i of every joint, error on a twin axis.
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


def paper_figures(out: Path, results: Sequence[object]) -> list[Path]:
    """Fig. 5 (reference outputs), Fig. 6 (tracking error, no noise), Fig. 7 (with noise), in
    the paper's layout: (a) random theta0, (b) nominal-model theta0."""
    by_name = {r.scenario: r for r in results}
    written = []
    first = results[0].trajectory
    fig, ax = plt.subplots(figsize=(7, 3.5))
    for j in range(first.qM.shape[1]):
        ax.plot(first.t, first.qM[:, j], label=f"$q_{{M{j + 1}}}$")
    ax.set(xlabel="t (s)", ylabel="rad", title="Fig. 5: reference outputs of joints 1 and 2")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    written.append(out / "fig5_reference.png")
    fig.savefig(written[-1], dpi=120)
    plt.close(fig)

    for number, kind, title in ((6, "clean", "without"), (7, "noise", "with")):
        pair = [by_name.get(f"random-{kind}"), by_name.get(f"nominal-{kind}")]
        if not any(pair):
            continue
        fig, axes = plt.subplots(2, 1, figsize=(7, 6), sharex=True, squeeze=False)
        limit = 0.0
        labels = ("(a) random $\\theta_0$", "(b) nominal-model $\\theta_0$")
        for ax, r, label in zip(axes[:, 0], pair, labels, strict=True):
            if r is None:
                ax.set_visible(False)
                continue
            tr = r.trajectory
            err = tr.q - tr.qM
            limit = max(limit, float(np.abs(err).max()))
            for j in range(err.shape[1]):
                ax.plot(tr.t, err[:, j], lw=0.8, label=f"joint {j + 1}")
            ax.set(ylabel="$q - q_M$ (rad)", title=label)
            ax.grid(alpha=0.3)
            ax.legend(loc="upper right")
        for ax in axes[:, 0]:
            ax.set_ylim(-1.05 * limit, 1.05 * limit)
        axes[-1, 0].set_xlabel("t (s)")
        fig.suptitle(f"Fig. {number}: tracking error {title} measurement noise")
        fig.tight_layout()
        written.append(out / f"fig{number}_tracking_{kind}.png")
        fig.savefig(written[-1], dpi=120)
        plt.close(fig)
    return written


def joint_figure(path: Path, traj: Any, title: str) -> Path:
    """q_i and q_M,i over time, one panel per joint, error on a twin axis."""
    n = traj.q.shape[1]
    cols = 2 if n > 3 else 1
    rows = math.ceil(n / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(7 * cols, 2.2 * rows + 0.6), sharex=True,
                             squeeze=False)
    for i in range(rows * cols):
        ax = axes[i % rows, i // rows]
        if i >= n:
            ax.set_visible(False)
            continue
        ax.plot(traj.t, traj.qM[:, i], "k--", lw=1.0, label="$q_M$")
        ax.plot(traj.t, traj.q[:, i], lw=1.0, label="$q$")
        err = ax.twinx()
        err.plot(traj.t, traj.q[:, i] - traj.qM[:, i], "r", lw=0.6, alpha=0.7)
        err.set_ylabel("$q - q_M$", color="r")
        err.tick_params(axis="y", colors="r")
        ax.set_ylabel(f"joint {i + 1}")
        ax.grid(alpha=0.3)
        if i == 0:
            ax.legend(loc="upper left", fontsize=8)
    for ax in axes[-1]:
        ax.set_xlabel("t (s)")
    fig.suptitle(f"{title}: joint positions and reference")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
