"""The textbook closed form of the paper's two-link arm (spec Section 5; eq. 1 with the
paper's Table I): H(q), C(q, qd) qd, g(q) and the forward dynamics, in plain NumPy.

Part of the independent NumPy reference (`rmfc_codegen.reference_numpy` re-exports it): an
independent check of the derived model and a plant for the reference closed loop. Imports
nothing of the package.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

GRAVITY = 9.81


@dataclass(frozen=True)
class TwoLinkArm:
    """Textbook closed form of the paper's two-link arm (spec Section 5, TEAM.md): revolute
    links in a vertical plane, centre of mass at half length, J_i about the centre of mass,
    gravity along -y, q1 from the horizontal, q2 relative to link 1.

    Same NumPy methods as the derive stage's `Dynamics`, so it can stand in for it.
    """

    m: tuple[float, float] = (0.60, 7.02)
    J: tuple[float, float] = (4.50, 4.50)
    l: tuple[float, float] = (1.66, 2.04)  # noqa: E741 - the paper's name
    gravity_accel: float = GRAVITY
    n: int = 2

    @classmethod
    def paper(cls, nominal: bool = False) -> TwoLinkArm:
        """Table I of the paper: real (default) or nominal parameters."""
        if nominal:
            return cls(m=(0.48, 6.30), J=(4.80, 5.10), l=(1.60, 2.00))
        return cls()

    def mass_matrix(self, q: np.ndarray) -> np.ndarray:
        m1, m2 = self.m
        l1, l2 = self.l
        r1, r2 = 0.5 * l1, 0.5 * l2
        c2 = math.cos(q[1])
        h11 = m1 * r1**2 + m2 * (l1**2 + r2**2 + 2.0 * l1 * r2 * c2) + self.J[0] + self.J[1]
        h12 = m2 * (r2**2 + l1 * r2 * c2) + self.J[1]
        h22 = m2 * r2**2 + self.J[1]
        return np.array([[h11, h12], [h12, h22]])

    def coriolis(self, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
        """The vector C(q, qd) qd."""
        m2 = self.m[1]
        k = m2 * self.l[0] * 0.5 * self.l[1] * math.sin(q[1])
        return np.array([-k * (2.0 * qd[0] * qd[1] + qd[1] ** 2), k * qd[0] ** 2])

    def gravity(self, q: np.ndarray) -> np.ndarray:
        m1, m2 = self.m
        l1, l2 = self.l
        c1, c12 = math.cos(q[0]), math.cos(q[0] + q[1])
        g0 = self.gravity_accel
        return np.array(
            [
                (m1 * 0.5 * l1 + m2 * l1) * g0 * c1 + m2 * 0.5 * l2 * g0 * c12,
                m2 * 0.5 * l2 * g0 * c12,
            ]
        )

    def forward_dynamics(self, q: np.ndarray, qd: np.ndarray, tau: np.ndarray) -> np.ndarray:
        """qdd of H qdd + C qd + g = tau (eq. 1; tau includes the disturbance).

        Cramer's rule: for a 2x2 system it is exact to rounding and ~10x cheaper in NumPy
        than `np.linalg.solve`'s call overhead."""
        (h11, h12), (_, h22) = self.mass_matrix(q)
        r = tau - self.coriolis(q, qd) - self.gravity(q)
        det = h11 * h22 - h12 * h12
        return np.array([(h22 * r[0] - h12 * r[1]) / det, (h11 * r[1] - h12 * r[0]) / det])
