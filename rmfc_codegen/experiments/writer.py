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
`planned_files(names, ...)` lists, before the run, the files `write_results` will
write (the command checks them against its output folder first).
`format_table` / `format_joint_table` are the tables the commands print, with units, joint
labels and each window labelled by the part of it the run covers (`window_label`).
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

_UMASK = os.umask(0)
os.umask(_UMASK)
# tau_mean / tau_min / tau_max: tau over each output period [t_k, t_k+1) from every step
# (K-1 rows), tau_tv its total variation, tau_steps every step's: only where the run has them
TRAJECTORY_ARRAYS = ("t", "q", "qd", "qM", "qdM", "tau", "ghat", "vartheta", "status",
                     "tau_mean", "tau_min", "tau_max", "tau_tv", "tau_steps")


@contextlib.contextmanager
def atomic_path(path: Path) -> Iterator[Path]:
    """A temporary path beside `path`, renamed onto it when the block succeeds."""
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".part", dir=path.parent)
    os.close(fd)
    os.chmod(tmp, 0o666 & ~_UMASK)  # mkstemp makes 0600; a result file is as any other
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
    arrays = {k: np.asarray(getattr(tr, k)) for k in TRAJECTORY_ARRAYS
              if getattr(tr, k, None) is not None}
    arrays["theta0"] = np.asarray(result.theta0)
    if hasattr(tr, "theta_final"):
        arrays["theta_final"] = np.asarray(tr.theta_final)
    return arrays


def planned_files(names: Sequence[str], *, continuous: bool = True, joints: bool = False,
                  csv: bool = False, extra: Sequence[str] = ()) -> list[str]:
    """The files (relative to the output folder) that `write_results` writes for runs named
    `names` (continuous or sampled loops); `extra`: the command's own further files."""
    names = list(names)
    files = [f"{name}/results.npz" for name in names] + ["summary.json", "run.json"]
    files += figures.figure_names(names, continuous)
    files += ["joints.png"] if joints else []
    files += ["results.csv"] if csv else []
    return files + list(extra)


def window_label(name: str, horizon: float | None) -> str:
    """A window's label for a run of `horizon` s: "2-10" for a 20 s run, "2-5" for a 5 s run
    (the part it covers; summary.json keeps the window's own name)."""
    a, b = WINDOWS[name]
    if horizon is None or horizon >= b or horizon <= a:
        return name
    return f"{a:g}-{horizon:g}"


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
        units = ["m" if k == "prismatic" else "rad"
                 for k in getattr(results[0].experiment.plant, "joint_types", ())]
        written.append(figures.joint_figure(out / "joints.png", results[0].trajectory,
                                            joints_title, units))
    if csv:
        written.append(write_csv(out / "results.csv", results[0].trajectory))
    return written


def write_csv(path: Path, traj: object) -> Path:
    """One row per sample instant of a sampled run; tau and status of the period that starts
    there. The last instant starts no period: its row repeats the torque held up to it and
    the last step's status (no NaN; results.npz keeps t for the K + 1 instants and tau for
    the K periods apart)."""
    n = traj.q.shape[1]
    tau = np.vstack([traj.tau, traj.tau[-1:]])
    status = np.r_[traj.status, traj.status[-1:]]
    cols = [traj.t[:, None], traj.q, traj.qd, traj.qM, tau, status[:, None]]
    names = (["t"] + [f"q{i + 1}" for i in range(n)] + [f"qd{i + 1}" for i in range(n)]
             + [f"qM{i + 1}" for i in range(n)] + [f"tau{i + 1}" for i in range(n)]
             + ["status"])
    with atomic_path(path) as tmp:
        np.savetxt(tmp, np.hstack(cols), delimiter=",", header=",".join(names), comments="")
    return path


def format_table(summaries: Sequence[dict], horizon: float | None = None) -> str:
    """The paper's table: RMS of q - qM (rad) per window, joint 1 / joint 2, max |tau| (N m),
    min ghat, whether theta stayed in its box."""
    head = f"{'scenario':<14}" + "".join(
        f"{'rms ' + window_label(w, horizon) + ' s (rad)':>22}" for w in WINDOWS)
    head += f"{'max|tau| (N m)':>20}{'min ghat':>18}  box"
    sub = f"{'':<14}" + f"{'joint 1  joint 2':>22}" * len(WINDOWS) + f"{'j1':>10}{'j2':>10}"
    sub += f"{'j1':>9}{'j2':>9}"
    lines = [head, sub, "-" * len(head)]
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


def format_joint_table(summary: Mapping, first: np.ndarray, last: np.ndarray,
                       horizon: float | None = None,
                       joint_types: Sequence[str] = ()) -> str:
    """One row per joint (any arm): RMS of q - qM (rad, m for a prismatic joint) per window,
    over the first 10 % and the last 50 %, max |tau| (N m or N), min ghat; then the box and
    finiteness."""
    n = len(first)
    labels = [window_label(w, horizon) for w in WINDOWS]
    lines = [f"{'joint':>7} {'rms ' + labels[0] + ' s':>11} {'rms ' + labels[1] + ' s':>11} "
             f"{'rms ' + labels[2] + ' s':>12} {'rms 1st 10%':>12} {'rms last 50%':>13} "
             f"{'max|tau|':>10} {'min ghat':>10}"]
    for i in range(n):
        prismatic = i < len(joint_types) and joint_types[i] == "prismatic"
        cells = []
        for w in WINDOWS:
            v = summary["rms"].get(w)
            cells.append("-" if v is None else f"{v[i]:.4g}")
        tau = f"{summary['max_tau'][i]:.4g} {'N' if prismatic else 'Nm'}"
        lines.append(f"{i + 1:>3} ({'m' if prismatic else 'rad'}) {cells[0]:>11} {cells[1]:>11} "
                     f"{cells[2]:>12} {first[i]:>12.4g} {last[i]:>13.4g} {tau:>10} "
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
