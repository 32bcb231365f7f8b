"""Figures of merit of a run: the content of summary.json.

Per joint: RMS and max |q - q_M| over the paper's windows 0-2, 2-10 and 10-20 s
(`window_stats`), max |tau|, min ghat (eq. 15's divisor), whether theta stayed within
eps_theta of its box (the projection of eqs. 24-28), and, for every run but the paper's own
table, whether every value is finite. A sampled run reports its failed steps instead of
ghat and the box (the exported step keeps those inside its state).
"""

from __future__ import annotations

import numpy as np

from rmfc_codegen.experiments.experiment import Continuous, Experiment

WINDOWS = {"0-2": (0.0, 2.0), "2-10": (2.0, 10.0), "10-20": (10.0, 20.0)}
# The paper's table (summary.json of `rmfc paper`) has exactly these keys.
PAPER_KEYS = ("scenario", "rms", "max_abs", "max_tau", "min_ghat", "theta_in_box")


def window_stats(t: np.ndarray, err: np.ndarray) -> tuple[dict, dict]:
    """RMS and max |err| (per joint) over each window of WINDOWS ([a, b), the last one
    closed); None for a window the run does not get into."""
    rms, peak = {}, {}
    for name, (a, b) in WINDOWS.items():
        last = name == list(WINDOWS)[-1]
        m = (t >= a - 1e-9) & ((t <= b + 1e-9) if last else (t < b - 1e-9))
        if not m.any() or t[-1] <= a + 1e-9:  # the run ends before the window starts
            rms[name] = peak[name] = None
            continue
        rms[name] = [float(v) for v in np.sqrt(np.mean(err[m] ** 2, axis=0))]
        peak[name] = [float(v) for v in np.abs(err[m]).max(axis=0)]
    return rms, peak


def all_finite(traj: object, keys: tuple[str, ...]) -> bool:
    """No NaN or infinity in any of the trajectory's arrays `keys`."""
    return bool(all(np.all(np.isfinite(getattr(traj, k))) for k in keys))


def convergence(traj: object) -> tuple[np.ndarray, np.ndarray]:
    """(RMS of q - q_M over the first tenth, over the last half), per joint."""
    t, err = np.asarray(traj.t), np.asarray(traj.q) - np.asarray(traj.qM)
    horizon = t[-1] - t[0]
    first = t <= t[0] + 0.1 * horizon
    last = t >= t[0] + 0.5 * horizon
    return (np.sqrt(np.mean(err[first] ** 2, axis=0)),
            np.sqrt(np.mean(err[last] ** 2, axis=0)))


def summarise(experiment: Experiment, traj: object) -> dict:
    """The summary.json object of one run (module docstring)."""
    err = np.asarray(traj.q) - np.asarray(traj.qM)
    rms, peak = window_stats(np.asarray(traj.t), err)
    out = {
        "scenario": experiment.name,
        "rms": rms,
        "max_abs": peak,
        "max_tau": [float(v) for v in np.abs(traj.tau).max(axis=0)],
    }
    if isinstance(experiment.loop, Continuous):
        eps = experiment.config.adaptation.eps_theta
        out["min_ghat"] = [float(v) for v in np.asarray(traj.ghat).min(axis=0)]
        out["theta_in_box"] = bool(traj.box_violation_max <= eps * (1 + 1e-9))
        out["finite"] = all_finite(traj, ("q", "qd", "tau", "ghat", "vartheta"))
        # the paper's table keeps exactly its columns (tests/test_paper.py)
        return {k: out[k] for k in PAPER_KEYS} if experiment.metrics == "paper" else out
    half = len(err) // 2
    out["failed_steps"] = int(np.count_nonzero(traj.status))
    out["max_abs_error"] = [float(v) for v in np.abs(err).max(axis=0)]
    out["rms_second_half"] = [float(v) for v in np.sqrt(np.mean(err[half:] ** 2, axis=0))]
    out["finite"] = all_finite(traj, ("q", "qd", "tau"))
    return out
