"""The paper's equations as small pure functions on CasADi expressions (MX or SX).

Owns every law of the RMFC and its closed loop that involves no rule bookkeeping: the error
dynamics and their Lyapunov matrices (eq. 22, Section IV after eq. 28), the reference input
and model (eq. 3, Section V), the synthesis input (eq. 14), the sliding variable s_i and the
control law (eq. 15), the smooth projection, the dead zone and the parameter box of the
adaptation law (eqs. 24-28, spec Section 4) with its per-rule and per-joint raw rates, and
the disturbance (eq. 32). `rmfc_codegen.build` assembles them into the controller and the
closed loop; the embedded export uses the same functions, so both perform the same
floating-point operations in the same order and give the same bits.

Every function maps expressions to an expression and reads only the numbers it is given (a
config section or plain floats), nothing global.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from rmfc_codegen.config import Adaptation, Disturbance, ReferenceModel, RMFCConfig

# --- error dynamics (eq. 22) ---------------------------------------------------------------


def error_matrix(l1: float, l2: float) -> np.ndarray:
    """A_i = [[0, 1], [l1_i, l2_i]] of the tracking-error dynamics (eq. 22 read as in spec
    Section 3: Hurwitz for l1, l2 < 0)."""
    return np.array([[0.0, 1.0], [l1, l2]])


def lyapunov_matrix(a: np.ndarray, q: np.ndarray) -> np.ndarray:
    """P solving A^T P + P A = -Q (Section IV, after eq. 28).

    Vectorised (column-major vec): (I kron A^T + A^T kron I) vec(P) = -vec(Q), a 4 x 4 solve
    for the 2 x 2 error dynamics; unique because A is Hurwitz."""
    m = a.shape[0]
    eye = np.eye(m)
    lhs = np.kron(eye, a.T) + np.kron(a.T, eye)
    p = np.linalg.solve(lhs, -q.reshape(-1, order="F")).reshape(m, m, order="F")
    return (p + p.T) / 2.0


def lyapunov_matrices(config: RMFCConfig) -> np.ndarray:
    """(n x 2 x 2) stack of P_i for Q_i = q_weight_i I."""
    ref, ad = config.reference, config.adaptation
    return np.stack(
        [
            lyapunov_matrix(error_matrix(ref.l1[i], ref.l2[i]), ad.q_weight[i] * np.eye(2))
            for i in range(config.n)
        ]
    )


# --- reference model and control law (eqs. 3, 14, 15) ----------------------------------------


def reference_input(t: ca.MX, ref: ReferenceModel) -> ca.MX:
    """v(t), v_i = amplitude_i sin(frequency_i t + phase_i) (Section V)."""
    return ca.DM(list(ref.amplitude)) * ca.sin(
        ca.DM(list(ref.frequency)) * t + ca.DM(list(ref.phase))
    )


def reference_model(qm: ca.MX, qdm: ca.MX, t: ca.MX, ref: ReferenceModel) -> tuple[ca.MX, ca.MX]:
    """(qdM, qddM) with qddM = L1 qM + L2 qdM + v(t) (eq. 3)."""
    qddm = ca.DM(list(ref.l1)) * qm + ca.DM(list(ref.l2)) * qdm + reference_input(t, ref)
    return qdm, qddm


def synthesis_input(qbar: ca.MX, qdbar: ca.MX, t: ca.MX, ref: ReferenceModel) -> ca.MX:
    """ell = L1 qbar + L2 qdbar + v(t), the always-firing rule's recommendation (eq. 14)."""
    return ca.DM(list(ref.l1)) * qbar + ca.DM(list(ref.l2)) * qdbar + reference_input(t, ref)


def sliding_variable(e_pos: ca.MX, e_vel: ca.MX, lyap: np.ndarray) -> ca.MX:
    """s_i = b^T P_i e_i with b = [0, 1] (eqs. 24-28): the row P_i[1, :] applied to e_i."""
    return ca.DM(lyap[:, 1, 0]) * e_pos + ca.DM(lyap[:, 1, 1]) * e_vel


def control_law(ell: ca.MX, fhat: ca.MX, ghat: ca.MX, a_lr: ca.MX, phi: ca.MX) -> ca.MX:
    """tau_i = (ell_i - fhat_i - a_LR_i phi_i) / ghat_i (eq. 15)."""
    return (ell - fhat - a_lr * phi) / ghat


# --- adaptation law (eqs. 24-28, spec Section 4) ---------------------------------------------


def projection(value: ca.MX, raw: ca.MX, lower: float, upper: float, eps_theta: float) -> ca.MX:
    """Smooth component-wise projection onto [lower, upper] (eqs. 24-27, spec Section 4).

    Where a component is past its bound by dist and its raw derivative points further out,
    the derivative is scaled by 1 - min(1, dist / eps_theta); it is 0 from dist = eps_theta
    on, so the component stays within eps_theta of the box.
    """
    # Written around the box's middle so that each component costs a dozen vector passes:
    # dist = |value - mid| - half (negative inside), "further out" = raw (value - mid) > 0.
    mid, half = (upper + lower) / 2.0, (upper - lower) / 2.0
    offset = value - mid
    past = ca.fmin(1, ca.fmax(0, ca.fabs(offset) - half) * (1.0 / eps_theta))
    return raw - raw * (past * (raw * offset > 0))  # (no vector of ones to fill)


def dead_zone(s: ca.MX, d0: float) -> ca.MX:
    """The dead zone's switch (eqs. 24, 26): 0 where s_i^2 <= d0_i^2, else 1.

    The adaptation law multiplies its scalar gains by it, so that inside the dead zone both
    derivatives of joint i are exactly 0 at no cost per rule."""
    return ca.if_else(s**2 > d0**2, 1, 0)


def adaptation_gains(
    gate: ca.MX, s_i: ca.MX, tau_i: ca.MX, ad: Adaptation, i: int
) -> tuple[ca.MX, ca.MX, ca.MX, ca.MX]:
    """(a_beta, b_beta, a_omega, b_omega): the scalar gains of joint i's per-rule rates
    (eqs. 24, 25) with the dead zone's gate and R_i^-1 folded in, for `parameter_rate_raw`:
    beta: a = gate s_i / r_beta_i, b = gate sigma1 / r_beta_i; omega: a = gate tau_i s_i /
    r_omega_i, b = gate sigma1 / r_omega_i."""
    a_beta, b_beta = gate * s_i / ad.r_beta[i], gate * ad.sigma1 / ad.r_beta[i]
    a_omega = gate * tau_i * s_i / ad.r_omega[i]
    b_omega = gate * ad.sigma1 / ad.r_omega[i]
    return a_beta, b_beta, a_omega, b_omega


def parameter_boxes(ad: Adaptation, i: int) -> tuple[tuple[float, float], tuple[float, float]]:
    """(beta box, omega box) of joint i, the M_theta of eqs. 25, 27: [-beta_max_i, beta_max_i]
    and [omega_min_i, omega_max_i]."""
    return (-ad.beta_max[i], ad.beta_max[i]), (ad.omega_min[i], ad.omega_max[i])


def parameter_rate_raw(v: ca.MX, v0: ca.MX, m: ca.MX, a: ca.MX, b: ca.MX) -> ca.MX:
    """m a - b (v - v0): the raw rate of one block of theta_i before the projection (eq. 24,
    R_i^-1 (w_i s_i - sigma1 (theta_i - theta0_i)) with the scalar gains hoisted,
    `adaptation_gains`): beta: m = mu; omega: m = [mu; 1] (eq. 22's w_i = [mu; mu' tau_i])."""
    return m * a - b * (v - v0)


def parameter_derivative(
    v: ca.MX, v0: ca.MX, m: ca.MX, a: ca.MX, b: ca.MX, lower: float, upper: float, eps: float
) -> ca.MX:
    """proj(m a - b (v - v0)) (eqs. 24-27): `parameter_rate_raw` projected onto
    [lower, upper] (`projection`)."""
    return projection(v, parameter_rate_raw(v, v0, m, a, b), lower, upper, eps)


def vartheta_rate_raw(
    gate: ca.MX,
    phi: ca.MX,
    varphi: ca.MX,
    s: ca.MX,
    vartheta: ca.MX,
    vartheta0: float,
    sigma2: float,
    r_vartheta: float,
    leak: float = 0.0,
) -> ca.MX:
    """gate (phi varphi_i s_i - sigma2 (vartheta_i - vartheta0_i)) / r_vartheta_i: the raw
    rate of joint i's robust gain before the projection (eqs. 26, 28), dead zone included.

    `leak` > 0 (`Adaptation.vartheta_leak`, not the paper's) adds - leak (vartheta_i -
    vartheta0_i) / r_vartheta_i outside the gate: a leakage that acts inside the dead zone
    too. Under measurement noise phi varphi_i s_i >= 0 whenever the gate is open, and the
    paper's sigma2 acts only then, so vartheta only ever ratchets up (docs/discrete-rmfc.md,
    "Long runs"). leak = 0 builds the paper's expression exactly."""
    raw = gate * (phi * varphi * s - sigma2 * (vartheta - vartheta0)) / r_vartheta
    if leak == 0.0:
        return raw
    return raw - (leak / r_vartheta) * (vartheta - vartheta0)


def box_distance(value: ca.MX, lower: float, upper: float) -> ca.MX:
    """Largest distance of any component of value outside [lower, upper] (0 inside).

    As max(0, max(value) - upper, lower - min(value)): rounding is monotone, so this is
    exactly the largest component-wise distance, for two reductions and no vector pass."""
    return ca.fmax(0, ca.fmax(ca.mmax(value) - upper, lower - ca.mmin(value)))


# --- disturbance (eq. 32) --------------------------------------------------------------------


def disturbance(qd: ca.MX, t: ca.MX, dist: Disturbance, n: int) -> ca.MX:
    """Delta_i = sum_j G_ij sin(qd_j) + A_i sin(w t) (eq. 32), zero when disabled."""
    if not dist.enabled:
        return ca.MX.zeros(n, 1)
    gain = ca.DM(np.array(dist.velocity_gain, dtype=float))
    return ca.mtimes(gain, ca.sin(qd)) + ca.DM(list(dist.time_amplitude)) * ca.sin(
        dist.time_frequency * t
    )

