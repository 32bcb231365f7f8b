"""Is the mass matrix H(q) invertible? `mass_matrix_problems(arm, dynamics, ranges)` samples
H at random configurations within the joint ranges and at every corner-free limit (each joint
at its lower and upper bound, the others mid-range) and names the joint whose motion has no
inertia there: the eigenvector of H's smallest eigenvalue points at it. A chain that passes
`check_file` can still have a singular H (a last link of zero inertia with its centre of
mass on its joint axis), and the forward dynamics H^-1 (tau - C qd - g) then fails.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

MAX_CONDITION = 1e12  # cond(H) above this: H^-1 has no significant digit left in double
SAMPLES = 32


def configurations(ranges: Sequence[tuple[float, float]], samples: int = SAMPLES,
                   seed: int = 0) -> np.ndarray:
    """Random q within `ranges`, the middle, and each joint at each of its limits."""
    lo, hi = np.array(ranges, dtype=float).T
    mid = (lo + hi) / 2
    rng = np.random.default_rng(seed)
    qs = [mid, *(lo + (hi - lo) * rng.random(len(lo)) for _ in range(samples))]
    for i in range(len(lo)):
        for bound in (lo[i], hi[i]):
            q = mid.copy()
            q[i] = bound
            qs.append(q)
    return np.array(qs)


def mass_matrix_problems(arm: object, dynamics: object, ranges: Sequence[tuple[float, float]],
                         samples: int = SAMPLES) -> list[str]:
    """One message per joint whose direction makes H singular or badly conditioned
    (cond > MAX_CONDITION) somewhere among `configurations(ranges)`; empty when H is fine."""
    names = [getattr(link, "joint_name", None) or getattr(link, "name", None) or f"joint {i + 1}"
             for i, link in enumerate(arm.links)]
    found: dict[int, str] = {}
    for q in configurations(ranges, samples):
        H = np.asarray(dynamics.mass_matrix(q), dtype=float)
        if not np.all(np.isfinite(H)):
            found.setdefault(-1, f"H(q) is not finite at q = {np.round(q, 4).tolist()}")
            continue
        values, vectors = np.linalg.eigh((H + H.T) / 2)
        top = max(abs(values[-1]), np.finfo(float).tiny)
        if values[0] > top / MAX_CONDITION:
            continue
        joint = int(np.argmax(np.abs(vectors[:, 0])))
        cond = "inf" if values[0] <= 0 else f"{top / values[0]:.3g}"
        found.setdefault(joint, (
            f"link {joint + 1} ({names[joint]}): the mass matrix H(q) is singular at "
            f"q = {np.round(q, 4).tolist()} (smallest eigenvalue {values[0]:.3g}, condition "
            f"{cond}); its joint moves no mass or inertia there: give the link a mass off the "
            "joint axis or an inertia about it"))
    return [found[k] for k in sorted(found)]
