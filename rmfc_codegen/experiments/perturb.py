"""Plant perturbations a campaign sweeps: a modified derive Arm, the controller unchanged.

A perturbation changes only `Experiment.plant`; `Experiment.model` stays the design arm, so
the controller (its configuration and the nominal theta0 fit) never learns of it (the runner
derives model and plant separately).

- `payload`: a point mass of `payload` x (last link's mass) at the end of the last link (the
  tool flange): for a planar link at (length, 0) from its joint, for a DH link at the origin
  of frame n (standard DH puts frame i at the far end of link i), for a URDF link
  (`FrameLink`) at the origin of its own frame, i.e. on the last joint's axis (a URDF names no
  flange; fixed links beyond the last joint are already merged into it). `payload_mass` gives
  the point mass in kg instead (`rmfc sampled --payload KG`). The last link's mass, centre
  of mass and inertia about the new centre of mass follow by the parallel-axis theorem.
- `mass_scale`: every link's mass and inertia times the factor (centres of mass unchanged).

Friction and rotor inertia change the plant's dynamics, not its link parameters:
`JointTerms` (viscous, Coulomb, armature per joint) enter the plant of the sampled loop and
of the continuous closed loop alike as H(q) + diag(armature) and tau - viscous qd -
coulomb tanh(qd / COULOMB_VELOCITY) (`plant_acceleration`, `plant_with_terms`; issue 11).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import casadi as ca
import numpy as np

from derive import DHLink, PlanarLink
from derive.arm import FrameLink


def _with_point_mass(link: object, extra: float) -> object:
    """`link` with a point mass `extra` (kg) added at its far end (module docstring)."""
    m = link.mass
    total = m + extra
    if isinstance(link, PlanarLink):
        com = np.array(link.com, dtype=float)
        tip = np.array([link.length, 0.0])
        new = (m * com + extra * tip) / total
        inertia = (link.inertia + m * float(np.sum((com - new) ** 2))
                   + extra * float(np.sum((tip - new) ** 2)))
        return replace(link, mass=total, com=(float(new[0]), float(new[1])), inertia=inertia)
    if isinstance(link, DHLink | FrameLink):
        com = np.array(link.com, dtype=float)
        tip = np.zeros(3)
        new = (m * com + extra * tip) / total

        def shift(r: np.ndarray) -> np.ndarray:  # parallel-axis term of a unit mass at r
            return float(r @ r) * np.eye(3) - np.outer(r, r)

        inertia = (np.array(link.inertia, dtype=float) + m * shift(com - new)
                   + extra * shift(tip - new))
        return replace(link, mass=total, com=tuple(float(v) for v in new),
                       inertia=tuple(tuple(float(v) for v in row) for row in inertia))
    raise TypeError(f"not a derive link: {link!r}")  # pragma: no cover - Arm validates links


def _scaled(link: object, factor: float) -> object:
    """`link` with its mass and inertia times `factor`."""
    if isinstance(link, PlanarLink):
        return replace(link, mass=link.mass * factor, inertia=link.inertia * factor)
    return replace(link, mass=link.mass * factor,
                   inertia=tuple(tuple(v * factor for v in row) for row in link.inertia))


def perturbed_plant(arm: object, *, payload: float = 0.0, mass_scale: float = 1.0,
                    payload_mass: float = 0.0) -> object:
    """The plant `arm` with every link's mass and inertia scaled by `mass_scale`, then a
    payload of `payload` x the (scaled) last link's mass plus `payload_mass` kg at its end;
    `arm` itself when all are neutral (so an unperturbed run derives one model, not two)."""
    if payload == 0.0 and mass_scale == 1.0 and payload_mass == 0.0:
        return arm
    links = [_scaled(link, mass_scale) for link in arm.links] if mass_scale != 1.0 else list(
        arm.links)
    extra = payload * links[-1].mass + payload_mass
    if extra:
        links[-1] = _with_point_mass(links[-1], extra)
    return replace(arm, links=tuple(links))


# rad/s (m/s) over which Coulomb friction rises to its level: tanh(qd / v) instead of sgn(qd),
# so CVODES sees a smooth right-hand side; 1 mrad/s is far below the reference's speeds.
COULOMB_VELOCITY = 1e-3


@dataclass(frozen=True)
class JointTerms:
    """Per-joint plant terms beyond the rigid bodies (each n values >= 0, N m s/rad, N m,
    kg m^2): viscous and Coulomb friction, rotor inertia reflected to the joint."""

    viscous: tuple[float, ...]
    coulomb: tuple[float, ...]
    armature: tuple[float, ...]


def joint_terms(loop: object, n: int) -> JointTerms | None:
    """A loop's `viscous`, `coulomb` and `armature` fields (None: 0 on every joint) as
    `JointTerms`, None when all are 0 (so an unperturbed run builds the plain plant)."""
    values = [tuple(float(v) for v in (getattr(loop, k) or (0.0,) * n))
              for k in ("viscous", "coulomb", "armature")]
    return None if not any(any(v) for v in values) else JointTerms(*values)


def plant_with_terms(dynamics: object, terms: JointTerms | None) -> object:
    """The plant as `build.as_plant` takes it: `dynamics` itself without terms, else the
    callable (q, qd, tau, t) -> `plant_acceleration` (the continuous closed loop's plant)."""
    if terms is None:
        return dynamics
    return lambda q, qd, tau, t: plant_acceleration(dynamics, q, qd, tau, terms)


def plant_acceleration(dynamics: object, q: ca.SX, qd: ca.SX, tau: ca.SX,
                       terms: JointTerms | None) -> ca.SX:
    """qdd of the plant for the applied tau (disturbance included by the caller): derive's
    forward dynamics, or with `terms` (H + diag(armature)) qdd = tau - viscous qd -
    coulomb tanh(qd / COULOMB_VELOCITY) - C qd - g."""
    if terms is None:
        return dynamics.forward(q, qd, tau)
    friction = (ca.DM(terms.viscous) * qd
                + ca.DM(terms.coulomb) * ca.tanh(qd / COULOMB_VELOCITY))
    mass = dynamics.H(q) + ca.diag(ca.DM(terms.armature))
    return ca.solve(mass, tau - friction - dynamics.Cqd(q, qd) - dynamics.g(q))
