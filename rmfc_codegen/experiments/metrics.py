"""Figures of merit of a run: the content of summary.json.

Per joint: RMS and max |q - q_M| over the paper's windows 0-2, 2-10 and 10-20 s
(`window_stats`), max |tau| (over every step where the run has tau's statistics,
`max_abs_tau`), min ghat (eq. 15's divisor), whether theta stayed within
eps_theta of its box (the projection of eqs. 24-28), and, for every run but the paper's own
table, whether every value is finite. A sampled run reports its failed steps instead of
ghat and the box (the exported step keeps those inside its state). Every run but the
paper's table also reports how much of each of the plant's joint limits it used
(`limit_use`).
"""

from __future__ import annotations

import numpy as np

from rmfc_codegen.experiments.experiment import Continuous, Experiment
from rmfc_codegen.laws import lyapunov_matrices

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


def max_abs_tau(traj: object) -> np.ndarray:
    """max |tau| per joint: over every step where the run carries tau's per-period extremes
    (tau_min, tau_max) and the final sample, else over the stored samples."""
    tau = np.abs(np.asarray(traj.tau))
    lo, hi = getattr(traj, "tau_min", None), getattr(traj, "tau_max", None)
    if lo is None or hi is None:
        return tau.max(axis=0)
    return np.vstack([np.abs(lo), np.abs(hi), tau[-1:]]).max(axis=0)


def _fraction(peak: np.ndarray, limits: list) -> list[float | None]:
    return [None if lim is None else float(p / lim) for p, lim in zip(peak, limits,
                                                                        strict=True)]


def limit_use(plant: object, traj: object) -> dict:
    """The largest fraction of each joint limit of `plant` (a derive Arm: its links'
    ``effort``, ``velocity`` and ``range``) the run used, None where the arm gives no limit:

    - effort: max |tau| / effort (over every step where the run has tau's extremes), the
      effort being the limits the loop clamped to where it did (`traj.effort`: --effort or
      a campaign's effort_factor), else the arm's own;
    - velocity: max |qd| / velocity over the stored samples;
    - range: max |q - centre| / half range, centre = (lower + upper) / 2 (below 1: inside
      the range), with range_margin = min over t of the distance to the nearer limit
      (rad or m; negative: the joint left its range) and in_range = range_margin >= 0."""
    links = plant.links
    q, qd = np.asarray(traj.q, dtype=float), np.asarray(traj.qd, dtype=float)
    ranges = [link.range for link in links]
    clamped = getattr(traj, "effort", None)
    effort = ([link.effort for link in links] if clamped is None
              else [float(v) for v in np.asarray(clamped, dtype=float)])
    out = {"effort": _fraction(max_abs_tau(traj), effort),
           "velocity": _fraction(np.abs(qd).max(axis=0), [link.velocity for link in links])}
    use, margin = [], []
    for i, r in enumerate(ranges):
        if r is None:
            use.append(None)
            margin.append(None)
            continue
        lo, hi = r
        use.append(float(np.abs(q[:, i] - 0.5 * (lo + hi)).max() / (0.5 * (hi - lo))))
        margin.append(float(np.minimum(q[:, i] - lo, hi - q[:, i]).min()))
    out["range"] = use
    out["range_margin"] = margin
    out["in_range"] = [None if m is None else bool(m >= 0) for m in margin]
    return out


def summarise(experiment: Experiment, traj: object) -> dict:
    """The summary.json object of one run (module docstring)."""
    err = np.asarray(traj.q) - np.asarray(traj.qM)
    rms, peak = window_stats(np.asarray(traj.t), err)
    out = {
        "scenario": experiment.name,
        "rms": rms,
        "max_abs": peak,
        "max_tau": [float(v) for v in max_abs_tau(traj)],
    }
    if isinstance(experiment.loop, Continuous):
        eps = experiment.config.adaptation.eps_theta
        out["min_ghat"] = [float(v) for v in np.asarray(traj.ghat).min(axis=0)]
        out["theta_in_box"] = bool(traj.box_violation_max <= eps * (1 + 1e-9))
        out["finite"] = all_finite(traj, ("q", "qd", "tau", "ghat", "vartheta"))
        if getattr(traj, "tau_tv", None) is not None:  # N m over the run, every step
            out["tau_tv"] = [float(v) for v in traj.tau_tv]
        if experiment.metrics == "paper":  # exactly its columns (tests/test_paper.py)
            return {k: out[k] for k in PAPER_KEYS}
        out["limit_use"] = limit_use(experiment.plant, traj)
        return out
    half = len(err) // 2
    out["failed_steps"] = int(np.count_nonzero(traj.status))
    out["max_abs_error"] = [float(v) for v in np.abs(err).max(axis=0)]
    out["rms_second_half"] = [float(v) for v in np.sqrt(np.mean(err[half:] ** 2, axis=0))]
    out["finite"] = all_finite(traj, ("q", "qd", "tau"))
    out.update(sampled_metrics(experiment, traj))
    out["limit_use"] = limit_use(experiment.plant, traj)
    return out


def lyapunov_error_part(config: object, traj: object) -> np.ndarray | None:
    """V_e = 1/2 sum_i e_i^T P_i e_i at every sample instant, e_i = [q_i - qM_i, qd_i -
    qdM_i] of the plant (the spec's Lyapunov function without its parameter-error terms,
    which need the unknown theta*, vartheta*); None without qdM."""
    if getattr(traj, "qdM", None) is None:
        return None
    p = lyapunov_matrices(config)
    e1, e2 = np.asarray(traj.q) - traj.qM, np.asarray(traj.qd) - traj.qdM
    per_joint = p[:, 0, 0] * e1**2 + 2 * p[:, 0, 1] * e1 * e2 + p[:, 1, 1] * e2**2
    return 0.5 * per_joint.sum(axis=1)


def sampled_metrics(experiment: Experiment, traj: object) -> dict:
    """A sampled run's issue-11 figures: tau's total variation per second and the fraction
    of periods at the effort limit, per joint; theta in its box (where the controller's
    state is known); V_e (`lyapunov_error_part`) at each window's end and its largest
    increase between samples; finite including vartheta and ghat."""
    tau, t = np.asarray(traj.tau), np.asarray(traj.t)
    span = max(t[-1] - t[0], 1e-300)
    out = {"tau_tv_per_s": [float(v) for v in np.abs(np.diff(tau, axis=0)).sum(axis=0) / span]}
    # the part of each window the run covers, [start, end] in s (None: never entered)
    out["window_bounds"] = {name: ([a, float(min(b, t[-1]))] if t[-1] > a + 1e-9 else None)
                            for name, (a, b) in WINDOWS.items()}
    effort = getattr(traj, "effort", None)
    at_limit = (np.zeros_like(tau, dtype=bool) if effort is None
                else np.abs(tau) >= np.asarray(effort) * (1 - 1e-12))
    out["saturation_fraction"] = [float(v) for v in at_limit.mean(axis=0)]
    bv = getattr(traj, "box_violation_max", None)
    eps = experiment.config.adaptation.eps_theta
    out["theta_in_box"] = None if bv is None else bool(bv <= eps * (1 + 1e-9))
    v = lyapunov_error_part(experiment.config, traj)
    if v is not None:
        ends = {name: (float(v[np.searchsorted(t, b - 1e-9).clip(0, len(t) - 1)])
                       if t[-1] >= a + 1e-9 else None)
                for name, (a, b) in WINDOWS.items()}
        out["lyapunov_at_window_end"] = ends
        out["lyapunov_max_increase"] = float(np.max(np.diff(v))) if len(v) > 1 else 0.0
    keys = tuple(k for k in ("q", "qd", "tau", "vartheta", "ghat")
                 if getattr(traj, k, None) is not None)
    out["finite"] = all_finite(traj, keys)
    return out
