"""Pinocchio (PyPI ``pin``, optional: ``pip install 'rmfc-codegen[plant]'``) as an
independent rigid-body engine for an arm: the test suite's oracle and the sampled loop's
alternative plant.

Why Pinocchio: a well-kept rigid-body dynamics library (Carpentier et al., "The Pinocchio
C++ library", SII 2019) that computes the same quantities by other algorithms (CRBA for
H(q), RNEA for C(q, qd) qd + g(q), ABA for the forward dynamics) straight from the URDF's
joint frames, so an error in derive's Lagrangian derivation cannot hide in both.

`PinocchioArm.from_urdf(path, joints, ...)` builds the model of a URDF (a reduced model when
joints are locked: `pinocchio.buildReducedModel`, which merges the locked bodies' inertia as
`derive.urdf_chain` does), orders its velocity coordinates as derive's joints (by URDF joint
name) and maps q to Pinocchio's configuration (a ``continuous`` joint has nq = 2:
(cos q, sin q)). `PinocchioArm.from_arm(arm)` goes through `derive.urdf.arm_to_urdf`.
"""

from __future__ import annotations

import sys
import tempfile
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from .urdf import arm_to_urdf

# Where the example-robot-data package (PyPI, cmeel layout) puts its URDFs, under a
# site-packages folder.
ROBOTS_SUBDIR = Path("cmeel.prefix") / "share" / "example-robot-data" / "robots"


def robots_dir() -> Path | None:
    """The example-robot-data ``robots`` folder of the installed package, or None."""
    for entry in sys.path:
        candidate = Path(entry) / ROBOTS_SUBDIR
        if candidate.is_dir():
            return candidate
    return None


def _pinocchio() -> Any:
    # Lazy: pinocchio is an optional extra ([plant]) and takes ~0.3 s to import; only the
    # oracle tests and `--plant-engine pinocchio` need it.
    try:
        import pinocchio
    except ImportError:
        raise ImportError("the Pinocchio plant needs the package pin: "
                          "pip install 'rmfc-codegen[plant]' (or pip install pin)") from None
    return pinocchio


class PinocchioArm:
    """H, C qd, g and forward dynamics of a Pinocchio model, in derive's joint order."""

    def __init__(self, model: Any, joints: Sequence[str]):
        pin = _pinocchio()
        self.pin, self.model, self.data = pin, model, model.createData()
        names = list(model.names)
        missing = [name for name in joints if name not in names]
        if missing or len(joints) != model.nv:
            raise ValueError(f"Pinocchio model joints {names[1:]} do not match {list(joints)}")
        ids = [names.index(name) for name in joints]
        self.n = len(joints)
        self.v_index = np.array([model.joints[i].idx_v for i in ids])
        self.q_index = [(model.joints[i].idx_q, model.joints[i].nq) for i in ids]

    @classmethod
    def from_urdf(cls, path: str | Path, joints: Sequence[str],
                  gravity: Sequence[float] | None = None,
                  locked: Mapping[str, float] | None = None) -> PinocchioArm:
        """The model of a URDF file; ``joints``: URDF names of derive's joints in order;
        ``gravity`` in the URDF root frame (default Pinocchio's, -9.81 z); ``locked``: the
        other moving joints and their values (a reduced model)."""
        pin = _pinocchio()
        model = pin.buildModelFromUrdf(str(path))
        if locked:
            names = list(model.names)
            ids = [names.index(name) for name in locked if name in names]
            q_ref = pin.neutral(model)
            for name, value in locked.items():
                if name in names:
                    joint = model.joints[names.index(name)]
                    q_ref[joint.idx_q:joint.idx_q + joint.nq] = _config(joint.nq, value)
            model = pin.buildReducedModel(model, ids, q_ref)
        if gravity is not None:
            model.gravity.linear = np.asarray(gravity, float)
        return cls(model, joints)

    @classmethod
    def from_arm(cls, arm: Any) -> PinocchioArm:
        """The model of a derive Arm (through its URDF, `derive.urdf.arm_to_urdf`)."""
        with tempfile.TemporaryDirectory() as folder:
            path = Path(folder) / "arm.urdf"
            path.write_text(arm_to_urdf(arm))
            names = [link.joint_name or f"joint{i + 1}" for i, link in enumerate(arm.links)]
            return cls.from_urdf(path, names)

    def config(self, q: Sequence[float]) -> np.ndarray:
        """Pinocchio's configuration vector of derive's q."""
        out = self.pin.neutral(self.model)
        for (start, nq), value in zip(self.q_index, q, strict=True):
            out[start:start + nq] = _config(nq, float(value))
        return out

    def _v(self, x: Sequence[float]) -> np.ndarray:
        out = np.zeros(self.model.nv)
        out[self.v_index] = np.asarray(x, float)
        return out

    def mass_matrix(self, q: Sequence[float]) -> np.ndarray:
        """H(q) by CRBA (Pinocchio fills the upper triangle)."""
        h = self.pin.crba(self.model, self.data, self.config(q))
        h = np.triu(h) + np.triu(h, 1).T
        return h[np.ix_(self.v_index, self.v_index)]

    def gravity(self, q: Sequence[float]) -> np.ndarray:
        """g(q) = RNEA(q, 0, 0)."""
        return self.pin.computeGeneralizedGravity(self.model, self.data,
                                                  self.config(q))[self.v_index].copy()

    def coriolis(self, q: Sequence[float], qd: Sequence[float]) -> np.ndarray:
        """C(q, qd) qd = RNEA(q, qd, 0) - g(q)."""
        zero = np.zeros(self.model.nv)
        both = self.pin.rnea(self.model, self.data, self.config(q), self._v(qd), zero)
        return both[self.v_index] - self.gravity(q)

    def forward_dynamics(self, q: Sequence[float], qd: Sequence[float],
                         tau: Sequence[float]) -> np.ndarray:
        """qdd = ABA(q, qd, tau)."""
        qdd = self.pin.aba(self.model, self.data, self.config(q), self._v(qd), self._v(tau))
        return np.asarray(qdd)[self.v_index].copy()


def _config(nq: int, value: float) -> np.ndarray:
    """A 1-DOF joint's configuration entries: [q], or [cos q, sin q] for a continuous one."""
    return np.array([value]) if nq == 1 else np.array([np.cos(value), np.sin(value)])


# Joint speed and torque bounds of random test states where the arm gives no limit, and the
# revolute range where it gives none.
DEFAULT_SPEED = 2.0  # rad/s or m/s
DEFAULT_TORQUE = 10.0  # N m or N
DEFAULT_RANGE = (-np.pi, np.pi)


def random_states(arm: Any, rng: np.random.Generator, count: int
                  ) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """(q, qd, tau) drawn uniformly within the arm's limits (``range``, ``velocity``,
    ``effort``; the defaults above where a link gives none)."""
    out = []
    for _ in range(count):
        q, qd, tau = (np.empty(arm.n) for _ in range(3))
        for i, link in enumerate(arm.links):
            lo, hi = link.range if link.range is not None else DEFAULT_RANGE
            q[i] = rng.uniform(lo, hi)
            speed = link.velocity if link.velocity is not None else DEFAULT_SPEED
            torque = link.effort if link.effort is not None else DEFAULT_TORQUE
            qd[i], tau[i] = rng.uniform(-speed, speed), rng.uniform(-torque, torque)
        out.append((q, qd, tau))
    return out


def relative_errors(dyn: Any, reference: PinocchioArm,
                    states: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray]]
                    ) -> dict[str, float]:
    """Worst relative error max|derive - Pinocchio| / max|Pinocchio| over ``states`` of H,
    C qd, g and the forward dynamics of a `derive.Dynamics` ``dyn``."""
    worst = {"H": 0.0, "Cqd": 0.0, "g": 0.0, "forward": 0.0}
    for q, qd, tau in states:
        pairs = {"H": (dyn.mass_matrix(q), reference.mass_matrix(q)),
                 "Cqd": (dyn.coriolis(q, qd), reference.coriolis(q, qd)),
                 "g": (dyn.gravity(q), reference.gravity(q)),
                 "forward": (dyn.forward_dynamics(q, qd, tau),
                             reference.forward_dynamics(q, qd, tau))}
        for key, (ours, theirs) in pairs.items():
            scale = max(float(np.abs(theirs).max()), np.finfo(float).tiny)
            worst[key] = max(worst[key], float(np.abs(ours - theirs).max()) / scale)
    return worst
