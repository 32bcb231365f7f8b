"""The one writer of results: arrays, summaries, the run's metadata and its figures.

`write_results(out, results, meta)` writes into the folder `out`:
- `<name>/results.npz` per run: every array the trajectory has (continuous: t, q, qd, qM,
  qdM, tau, ghat, vartheta, theta_final; sampled: t, q, qd, qM, tau, status), and theta0;
- `summary.json`: the list of the runs' summaries (`experiments.metrics`);
- `run.json`: `meta` plus each run's wall time and nominal fit report;
- the figures: Figs. 5-7 (`figures.paper_figures`), and `joints.png` where asked;
- optionally `results.csv` for a single sampled run (one row per sample instant).
Each file goes to a temporary name in the same folder first and is renamed into place, so an
interrupted run never leaves a half-written file under a final name.
`format_table` / `format_joint_table` are the tables the commands print.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import tempfile
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path

import numpy as np

from rmfc_codegen.experiments import figures
from rmfc_codegen.experiments.metrics import WINDOWS

TRAJECTORY_ARRAYS = ("t", "q", "qd", "qM", "qdM", "tau", "ghat", "vartheta", "status")


@contextlib.contextmanager
def atomic_path(path: Path) -> Iterator[Path]:
    """A temporary path beside `path`, renamed onto it when the block succeeds."""
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".part", dir=path.parent)
    os.close(fd)
    try:
        yield Path(tmp)
        os.replace(tmp, path)
    finally:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)


def write_text(path: Path, text: str) -> Path:
    """`text` into `path`, atomically."""
    with atomic_path(path) as tmp:
        tmp.write_text(text)
    return path


def write_npz(path: Path, arrays: Mapping[str, np.ndarray]) -> Path:
    """Compressed arrays into `path`, atomically."""
    buffer = io.BytesIO()
    np.savez_compressed(buffer, **arrays)
    with atomic_path(path) as tmp:
        tmp.write_bytes(buffer.getvalue())
    return path


def trajectory_arrays(result: object) -> dict[str, np.ndarray]:
    """The arrays of results.npz of one run."""
    tr = result.trajectory
    arrays = {k: np.asarray(getattr(tr, k)) for k in TRAJECTORY_ARRAYS if hasattr(tr, k)}
    arrays["theta0"] = np.asarray(result.theta0)
    if hasattr(tr, "theta_final"):
        arrays["theta_final"] = np.asarray(tr.theta_final)
    return arrays


def write_results(out: Path, results: Sequence[object], meta: Mapping, *,
                  joints_title: str | None = None, csv: bool = False) -> list[Path]:
    """Write `results` into `out` (module docstring); returns the written files."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for r in results:
        d = out / r.scenario
        d.mkdir(exist_ok=True)
        written.append(write_npz(d / "results.npz", trajectory_arrays(r)))
    summaries = [r.summary for r in results]
    written.append(write_text(out / "summary.json", json.dumps(summaries, indent=2) + "\n"))
    meta = dict(meta)
    meta["scenarios"] = {
        r.scenario: {"seconds": round(r.seconds, 3),
                     "fit": None if r.fit is None else r.fit.__dict__}
        for r in results
    }
    written.append(write_text(out / "run.json", json.dumps(meta, indent=2, default=str) + "\n"))
    written += figures.paper_figures(out, results)
    if joints_title is not None:
        written.append(figures.joint_figure(out / "joints.png", results[0].trajectory,
                                            joints_title))
    if csv:
        written.append(write_csv(out / "results.csv", results[0].trajectory))
    return written


def write_csv(path: Path, traj: object) -> Path:
    """One row per sample instant of a sampled run; tau and status of the period that starts
    there (the last instant starts no period: NaN torque, status -1)."""
    n = traj.q.shape[1]
    tau = np.vstack([traj.tau, np.full((1, n), np.nan)])
    status = np.r_[traj.status, -1]
    cols = [traj.t[:, None], traj.q, traj.qd, traj.qM, tau, status[:, None]]
    names = (["t"] + [f"q{i + 1}" for i in range(n)] + [f"qd{i + 1}" for i in range(n)]
             + [f"qM{i + 1}" for i in range(n)] + [f"tau{i + 1}" for i in range(n)]
             + ["status"])
    with atomic_path(path) as tmp:
        np.savetxt(tmp, np.hstack(cols), delimiter=",", header=",".join(names), comments="")
    return path


def format_table(summaries: Sequence[dict]) -> str:
    """The paper's table: RMS of q - qM per window and joint, max |tau|, min ghat, box."""
    head = f"{'scenario':<14}" + "".join(f"{'rms ' + w + ' s':>22}" for w in WINDOWS)
    head += f"{'max|tau| (N m)':>20}{'min ghat':>18}  box"
    lines = [head, "-" * len(head)]
    for s in summaries:
        row = f"{s['scenario']:<14}"
        for w in WINDOWS:
            v = s["rms"][w]
            row += f"{'-':>22}" if v is None else f"{v[0]:>11.4f}{v[1]:>11.4f}"
        row += f"{s['max_tau'][0]:>10.1f}{s['max_tau'][1]:>10.1f}"
        row += f"{s['min_ghat'][0]:>9.4f}{s['min_ghat'][1]:>9.4f}"
        row += "  ok" if s["theta_in_box"] else "  OUT"
        lines.append(row)
    return "\n".join(lines)


def format_joint_table(summary: Mapping, first: np.ndarray, last: np.ndarray) -> str:
    """One row per joint (any arm): RMS per window, first 10 % and last 50 %, max |tau|,
    min ghat; then the box and finiteness."""
    n = len(first)
    lines = [f"{'joint':>5} {'rms 0-2 s':>11} {'rms 2-10 s':>11} {'rms 10-20 s':>12} "
             f"{'rms 1st 10%':>12} {'rms last 50%':>13} {'max|tau|':>10} {'min ghat':>10}"]
    for i in range(n):
        cells = []
        for w in WINDOWS:
            v = summary["rms"].get(w)
            cells.append("-" if v is None else f"{v[i]:.4g}")
        lines.append(f"{i + 1:>5} {cells[0]:>11} {cells[1]:>11} {cells[2]:>12} "
                     f"{first[i]:>12.4g} {last[i]:>13.4g} {summary['max_tau'][i]:>10.4g} "
                     f"{summary['min_ghat'][i]:>10.4g}")
    lines.append("parameters within eps_theta of their box: "
                 + ("yes" if summary["theta_in_box"] else "NO")
                 + "; all values finite: " + ("yes" if summary.get("finite", True) else "NO"))
    return "\n".join(lines)


def format_sampled(summary: Mapping, label: str) -> str:
    """What `rmfc sampled` prints: failed steps, per joint max |q - qM| and the RMS over
    the second half of the run."""
    lines = [label, f"failed steps: {summary['failed_steps']}"]
    for i, (peak, rms) in enumerate(zip(summary["max_abs_error"], summary["rms_second_half"],
                                        strict=True)):
        lines.append(f"joint {i + 1}: max |q - qM| {peak:.4g} rad, "
                     f"RMS over the second half {rms:.4g} rad")
    return "\n".join(lines)
