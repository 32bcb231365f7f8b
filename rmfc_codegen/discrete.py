"""The RMFC as a discrete-time controller: one step over a sample period Ts (issue 11).

`discrete_step(controller, Ts, discretisation)` -> step(z, xbar, t, theta0) -> (z_next, tau),
z = [qM; qdM; theta; vartheta] (implicit: and [delta; s^]); the exported C computes the
same bits (`export.embedded_step`, tests/test_export_implicit.py):

- "explicit": the paper's law held per period (`export.sampled_step` is this form; the
  controller's Functions and `controller_terms` give the same bits, tested): tau of eq. 15
  from the start-of-period state with varphi_i = tanh(s_i phi_i / eps) of the measured s_i, the
  reference model (eq. 3) by one RK4 step, theta and vartheta by forward Euler of eqs.
  24-28, then clamped into the box widened by eps_theta (`step_box`).
- "implicit": the robust term by backward Euler (Acary and Brogliato 2010; derivation in
  docs/discrete-rmfc.md). With the nominal closed loop of eq. 15 (fhat = f, ghat = g) the
  error e_i obeys e' = A_i e - b vartheta_i phi_i tanh(s_i phi_i / eps), so over one period
  s_{k+1} = s~_i - kappa_i tanh(s_{k+1} phi_i / eps), with the predicted
  s~_i = b^T P_i expm(A_i Ts) e_i (`sliding_prediction`) and kappa_i = Ts P22_i vartheta_i
  phi_i (`robust_gain`); `implicit_sliding` solves that monotone scalar equation per joint
  and tau uses varphi_i = tanh(s_{k+1} phi_i / eps) in eq. 15, the vartheta update of eq. 26
  the same varphi_i. What it needs from the model: A_i, P_i (the design's) and the belief
  ghat_i = g_i already in eq. 15; nothing of the plant.

`effort` (n limits, N m or N): tau is clamped to [-effort, effort] and a joint whose
unclamped torque exceeds its limit keeps its theta_i and vartheta_i for that step
(conditional integration, the anti-windup of `anti_windup`); the adaptation sees the torque
applied.
"""

from __future__ import annotations

from dataclasses import replace

import casadi as ca
import numpy as np

from rmfc_codegen import laws
from rmfc_codegen.controller import adaptation_law, controller_terms

DISCRETISATIONS = ("implicit", "explicit")
# lambda of the one-step disturbance estimate of the implicit step (`disturbance_update`):
# delta_k = delta_{k-1} + lambda (s_k - s^_k). 1 is the deadbeat estimate (O(Ts^2) residual,
# noise passed at full gain); 0.3 measured best with the paper's measurement noise at 1 kHz
# (nominal-noise, 2-10 s RMS 0.0038 / 0.0036 rad against 0.0155 / 0.0161 at 1;
# docs/discrete-rmfc.md), and clean runs are the same to 1e-4 rad.
DISTURBANCE_GAIN = 0.3
# Noisy sensors: the implicit robust term then removes the predicted sliding error s~ over
# NOISY_SLIDING_TIME s instead of in one sample (deadbeat; `sliding_samples`). In the
# boundary layer the applied term is s~ / kappa, so measurement noise in s~ reaches tau at
# a gain 1 / (rho Ts); spreading the removal over m = sliding time / Ts samples divides that
# gain by m, independent of the rate. With the paper's noise at 1 kHz (m = 3, seed 0,
# random-noise) tau's total variation is 7.3e4 / 1.8e4 N m/s against 2.2e5 / 6.5e4
# deadbeat and 1.1e6 / 2.9e5 explicit. It slows the robust term too, which costs where
# ghat overestimates g (ur5_like, clean: joint 6's second-half RMS 0.034 rad deadbeat,
# 0.32 at 3 ms), so it is the design for noisy sensors only: `rmfc sampled --noise` takes
# it, `rmfc export-c --sliding-time` (default 0: deadbeat) and `--sliding-time` of `rmfc
# sampled` set it (docs/discrete-rmfc.md, "Noise").
NOISY_SLIDING_TIME = 3e-3
MAX_SLIDING_TIME = 1.0  # s: the largest sliding time an option takes
# Where `coupling_factor` looks for the design model's largest coupling: the reference path
# over its first DESIGN_SPAN s (the span of the nominal fit's training points, Remark 4) at
# DESIGN_PERIOD.
DESIGN_SPAN = 10.0
DESIGN_PERIOD = 0.01
DEFAULT_DISCRETISATION = "implicit"
# Newton steps of `implicit_sliding`: from the sign-limit start the iteration is monotone
# (tanh concave on the root's side), and 12 steps reach the root's tanh to 4.4e-16 for every
# kappa phi / eps in [1e-3, 1e6] and every s~ (docs/discrete-rmfc.md, tests/test_discrete.py).
# A fixed count, so that CasADi and generated C perform the same operations.
NEWTON_ITERATIONS = 12
# Terms of the Taylor series of `error_transition` after scaling by 2^-j to a norm <= 1/2:
# the truncation error is below 0.5^18 / 18! ~ 6e-22 relative.
EXPM_TERMS = 18


def check_discretisation(value: str) -> str:
    """One of DISCRETISATIONS, else ValueError naming the option."""
    if value not in DISCRETISATIONS:
        raise ValueError(f"--discretisation must be one of {', '.join(DISCRETISATIONS)}, "
                         f"got {value!r}")
    return value


def error_transition(a: np.ndarray, ts: float) -> np.ndarray:
    """expm(A Ts) of a small matrix by scaling and squaring of its Taylor series (the exact
    zero-order-hold transition of the nominal error dynamics e' = A e, eq. 22)."""
    m = np.asarray(a, dtype=float) * ts
    norm = np.abs(m).sum(axis=1).max()
    squarings = max(0, int(np.ceil(np.log2(norm / 0.5)))) if norm > 0.5 else 0
    m = m / 2.0**squarings
    term, total = np.eye(m.shape[0]), np.eye(m.shape[0])
    for j in range(1, EXPM_TERMS + 1):
        term = term @ m / j
        total = total + term
    for _ in range(squarings):
        total = total @ total
    return total


def prediction_rows(controller: object, ts: float) -> np.ndarray:
    """(n x 2) rows b^T P_i expm(A_i Ts): s~_i = row_i . e_i (`sliding_prediction`)."""
    ref = controller.config.reference
    rows = []
    for i in range(controller.n):
        phi = error_transition(laws.error_matrix(ref.l1[i], ref.l2[i]), ts)
        rows.append(controller.P[i][1, :] @ phi)
    return np.array(rows)


def sliding_prediction(e_pos: ca.MX, e_vel: ca.MX, rows: np.ndarray) -> ca.MX:
    """s~_i = b^T P_i expm(A_i Ts) e_i: s_i one period ahead under the nominal closed loop
    without the robust term (eqs. 15, 22 with fhat = f, ghat = g)."""
    return ca.DM(rows[:, 0]) * e_pos + ca.DM(rows[:, 1]) * e_vel


def robust_gain(controller: object, ts: float, vartheta: ca.MX, phi: ca.MX) -> ca.MX:
    """kappa_i = Ts (b^T P_i b) max(vartheta_i, 0) phi_i: how far the robust term of eq. 15
    moves s_i over one period at |varphi_i| = 1 (the input gain g_i / ghat_i taken as 1:
    eq. 15's own belief). vartheta_i >= 0 in every run (eq. 26 pulls it toward vartheta0 >
    0 and phi varphi s >= 0); the max keeps the equation monotone whatever the state."""
    p22 = ca.DM(controller.P[:, 1, 1])
    return ts * p22 * ca.fmax(vartheta, 0) * phi


def coupling_factor(mass_matrix: ca.Function, configurations: np.ndarray) -> float:
    """rho = max over `configurations` of the spectral radius of G diag(G)^-1, G = H(q)^-1
    of the design model: how much more the joints' robust torques move the sliding
    variables together than each alone (joint j's torque accelerates joint i by G_ij; eq.
    15 divides by ghat_j ~ G_jj). Its diagonal is 1, so rho >= 1; 1 for decoupled joints,
    1.88 for the paper's nominal arm. The implicit step assumes rho kappa_i, so the
    per-joint solution does not overshoot in the most coupled direction."""
    worst = 1.0
    for q in np.atleast_2d(configurations):
        g = np.linalg.inv(np.asarray(mass_matrix(q), dtype=float))
        worst = max(worst, float(np.max(np.abs(np.linalg.eigvals(g / np.diag(g))))))
    return worst


def design_coupling(controller: object, mass_matrix: ca.Function) -> float:
    """`coupling_factor` of the design model's `mass_matrix` along the controller's own
    reference path (qM by `reference_step`, every DESIGN_PERIOD s over DESIGN_SPAN s): the
    number the implicit step embeds (the exported C computes it the same way)."""
    n, h = controller.n, DESIGN_PERIOD
    qm, qdm, t = ca.MX.sym("qM", n), ca.MX.sym("qdM", n), ca.MX.sym("t")
    nxt = ca.vertcat(*reference_step(controller.reference, qm, qdm, t, h))
    one = ca.Function("ref", [ca.vertcat(qm, qdm), t], [nxt])
    steps = round(DESIGN_SPAN / h)
    ref = controller.config.reference
    path = np.asarray(one.mapaccum("path", steps, 1)(np.r_[ref.q0, ref.qd0],
                                                       (np.arange(steps) * h).reshape(1, -1)))
    return coupling_factor(mass_matrix, np.vstack([np.asarray(ref.q0, float), path[:n].T]))


def disturbance_update(delta: ca.MX, s: ca.MX, s_hat: ca.MX, gain: float) -> ca.MX:
    """delta_k = delta_{k-1} + gain (s_k - s^_k): the part of s_k that the last step's
    prediction s^_k (the root of `implicit_sliding`) did not see, i.e. the effect over one
    period of f - fhat, (g - ghat) tau, the disturbance and the coupling, integrated."""
    return delta + gain * (s - s_hat)


def state_size(controller: object, discretisation: str) -> int:
    """Entries of z: [qM; qdM; theta; vartheta] (2n + n(2N+1) + n), and for "implicit"
    also [delta; s^] (2n: `disturbance_update`)."""
    n = controller.n
    extra = 2 * n if discretisation == "implicit" else 0
    return 3 * n + n * controller.n_theta + extra


def initial_z(controller: object, theta0: np.ndarray, discretisation: str) -> np.ndarray:
    """z(0): the reference's start, theta0, vartheta0 (spec Section 2) and, for "implicit",
    delta = 0 and s^ = 0 (the sliding variable of q(0) = qM(0) at rest)."""
    config, n = controller.config, controller.n
    parts = [np.asarray(config.reference.q0, dtype=float),
             np.asarray(config.reference.qd0, dtype=float),
             np.asarray(theta0, dtype=float).ravel(),
             np.asarray(config.adaptation.vartheta0, dtype=float)]
    if discretisation == "implicit":
        parts.append(np.zeros(2 * n))
    return np.concatenate(parts)


def implicit_sliding(s_pred: ca.MX, kappa: ca.MX, slope: ca.MX,
                     iterations: int = NEWTON_ITERATIONS) -> ca.MX:
    """The root s of s + kappa tanh(slope s) = s_pred (kappa, slope >= 0), per entry.

    F(s) = s + kappa tanh(slope s) - s_pred is increasing (F' >= 1), so the root is unique;
    it lies between 0 and s_pred and has s_pred's sign. Newton from the sign-limit solution
    s0 = s_pred - clip(s_pred, -kappa, kappa) (the root for slope -> inf, Acary-Brogliato's
    projection) approaches it monotonically: F(s0) has the sign opposite to s_pred and F is
    concave on s_pred's side, so no iterate passes the root."""
    s = s_pred - ca.fmin(kappa, ca.fmax(-kappa, s_pred))
    for _ in range(iterations):
        th = ca.tanh(slope * s)
        s = s - (s + kappa * th - s_pred) / (1 + kappa * slope * (1 - th * th))
    return s


def anti_windup(tau: ca.MX, effort: np.ndarray | None) -> tuple[ca.MX, ca.MX]:
    """(applied torque, per-joint 1 where the update may run): tau clamped to
    [-effort, effort], and 0 on a joint whose unclamped |tau_i| exceeds effort_i
    (conditional integration: its theta_i, vartheta_i are held). No limit: (tau, 1)."""
    if effort is None:
        return tau, ca.DM.ones(tau.numel())
    limit = ca.DM(np.asarray(effort, dtype=float))
    applied = ca.fmin(limit, ca.fmax(-limit, tau))
    return applied, ca.fabs(tau) <= limit


def parameter_box(controller: object, widen: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """(lower, upper) of [theta; vartheta], entry by entry: the boxes M_theta x M_vartheta of
    eqs. 25, 27, 28, each widened by `widen` on both sides."""
    ad, rules = controller.config.adaptation, controller.rules
    lower, upper = [], []
    for i in range(controller.n):
        for (lo, hi), count in zip(laws.parameter_boxes(ad, i), (rules, rules + 1),
                                   strict=True):
            lower.append(np.full(count, lo - widen))
            upper.append(np.full(count, hi + widen))
    vmax = np.asarray(ad.vartheta_max, dtype=float) + widen
    return np.concatenate([*lower, -vmax]), np.concatenate([*upper, vmax])


def step_box(controller: object) -> tuple[np.ndarray, np.ndarray]:
    """(lower, upper) of [theta; vartheta] that each step clamps to: every box of eqs. 25,
    27, 28 widened by eps_theta (the band the continuous projection keeps, spec Section 4),
    the bounds of `export.sampled_step`'s clamp."""
    return parameter_box(controller, controller.config.adaptation.eps_theta)


def reference_step(reference: ca.Function, qm: ca.MX, qdm: ca.MX, t: ca.MX,
                   h: float) -> tuple[ca.MX, ca.MX]:
    """One classical RK4 step of the reference model (eq. 3), stage by stage: the same
    operations in the same order as `export.rk4_reference` (so the same bits)."""
    slopes = [_inline(reference, qm, qdm, t)]
    for dt in (h / 2, h / 2, h):
        k = slopes[-1]
        slopes.append(_inline(reference, qm + dt * k[0], qdm + dt * k[1], t + dt))
    k1, k2, k3, k4 = slopes
    return tuple(x + h / 6 * (k1[j] + 2 * k2[j] + 2 * k3[j] + k4[j])
                 for j, x in enumerate((qm, qdm)))


def _inline(f: ca.Function, *args: ca.MX) -> list[ca.MX]:
    """f(*args) expanded into the caller's graph (always_inline), not a call node."""
    return f.call(list(args), True, False)


def discrete_step(controller: object, sample_time: float,
                  discretisation: str = DEFAULT_DISCRETISATION,
                  effort: np.ndarray | None = None, coupling: float = 1.0,
                  disturbance_gain: float = DISTURBANCE_GAIN) -> ca.Function:
    """step(z, xbar, t, theta0) -> (z_next, tau) over one sample period (module docstring),
    z of `state_size`: tau of eq. 15 with the robust term of `discretisation` (implicit:
    the design model's `coupling_factor` and the estimate's `disturbance_gain`), clamped
    to `effort` (None: no limit) with the adaptation held on a saturated joint; reference
    by RK4 (eq. 3); theta, vartheta by forward Euler of eqs. 24-28 (dead zone and
    sigma-modification as in the continuous law), clamped into `step_box`."""
    check_discretisation(discretisation)
    ts = float(sample_time)
    n, n_th = controller.n, controller.n * controller.n_theta
    z = ca.MX.sym("z", state_size(controller, discretisation))
    xbar, t = ca.MX.sym("xbar", 2 * n), ca.MX.sym("t")
    theta0 = ca.MX.sym("theta0", n_th)
    qm, qdm = z[:n], z[n: 2 * n]
    theta, vartheta = z[2 * n: 2 * n + n_th], z[2 * n + n_th: 3 * n + n_th]
    memory: list[ca.MX] = []
    if discretisation == "explicit" and effort is None:
        (tau,) = _inline(controller.control, xbar, qm, qdm, theta, vartheta, t)
        theta_dot, vartheta_dot = _inline(
            controller.adaptation, xbar, qm, qdm, theta, vartheta, t, tau, theta0)
    else:
        terms = controller_terms(xbar, qm, qdm, theta, vartheta, t, controller.config,
                                 controller.rule_base, controller.P)
        varphi = terms.varphi
        if discretisation == "implicit":
            varphi, memory = _implicit_varphi(controller, ts, terms, xbar, z, coupling,
                                              disturbance_gain)
        tau = laws.control_law(terms.ell, terms.fhat, terms.ghat, varphi * vartheta, terms.phi)
        tau, hold = anti_windup(tau, effort)
        theta_dot, vartheta_dot = adaptation_law(
            replace(terms, varphi=varphi, tau=tau), vartheta, theta0, tau,
            controller.config.adaptation, n, controller.rules)
        if effort is not None:  # conditional integration: a saturated joint holds
            theta_dot = ca.vec(ca.repmat(hold.T, controller.n_theta, 1)) * theta_dot
            vartheta_dot = hold * vartheta_dot
    qm_next, qdm_next = reference_step(controller.reference, qm, qdm, t, ts)
    lower, upper = step_box(controller)
    new = ca.vertcat(theta + ts * theta_dot, vartheta + ts * vartheta_dot)
    clamped = ca.fmin(ca.DM(upper), ca.fmax(ca.DM(lower), new))
    z_next = ca.vertcat(qm_next, qdm_next, clamped, *memory)
    return ca.Function("step", [z, xbar, t, theta0], [z_next, tau],
                       ["z", "xbar", "t", "theta0"], ["z_next", "tau"], {"cse": True})


def _implicit_varphi(controller: object, ts: float, terms: object, xbar: ca.MX, z: ca.MX,
                     coupling: float, gain: float) -> tuple[ca.MX, list[ca.MX]]:
    """`implicit_varphi` with the slices of z = [qM; qdM; theta; vartheta; delta; s^]."""
    n, n_th = controller.n, controller.n * controller.n_theta
    qm, qdm = z[:n], z[n: 2 * n]
    vartheta = z[2 * n + n_th: 3 * n + n_th]
    delta_prev, s_hat = z[3 * n + n_th: 4 * n + n_th], z[4 * n + n_th:]
    return implicit_varphi(controller, ts, terms.s, terms.phi, xbar[:n] - qm, xbar[n:] - qdm,
                           vartheta, delta_prev, s_hat, coupling, gain)


def implicit_varphi(controller: object, ts: float, s: ca.MX, phi: ca.MX, e_pos: ca.MX,
                    e_vel: ca.MX, vartheta: ca.MX, delta_prev: ca.MX, s_hat: ca.MX,
                    coupling: float, gain: float) -> tuple[ca.MX, list[ca.MX]]:
    """(varphi_i = tanh(s_{k+1} phi_i / eps), [delta_k; s^_{k+1}]) of the implicit step
    (docs/discrete-rmfc.md, eq. 15's robust term by backward Euler): s~ =
    `sliding_prediction` of e = (e_pos, e_vel) + delta_k (`disturbance_update` from
    delta_prev, s and the last prediction s_hat), the root of `implicit_sliding` with
    coupling x `robust_gain`. The one formulation of the CasADi step (`discrete_step`) and
    of the exported C (`export.embedded_step`), so both perform the same operations."""
    delta = disturbance_update(delta_prev, s, s_hat, gain)
    rows = prediction_rows(controller, ts)
    s_pred = sliding_prediction(e_pos, e_vel, rows) + delta
    slope = phi / controller.config.adaptation.eps
    kappa = coupling * robust_gain(controller, ts, vartheta, phi)
    s_next = implicit_sliding(s_pred, kappa, slope)
    return ca.tanh(s_next * slope), [delta, s_next]


def sliding_samples(sliding_time: float, sample_time: float) -> float:
    """m = max(1, sliding_time / Ts): the samples over which the implicit robust term
    removes the predicted sliding error (1: deadbeat, also whenever Ts >= sliding_time)."""
    return max(1.0, sliding_time / sample_time)


def lag_factor(delay: int, filter_samples: float, sliding: float = 1.0) -> float:
    """How much more the implicit step assumes its robust term moves s_i than one sample of
    it does: m + 2 delay + filter_samples, m = `sliding` (`sliding_samples`, 1: deadbeat).
    The deadbeat fraction a of x_{k+1} = x_k - a x_{k-d} is stable only for
    a < 2 sin(pi / (2 (2d + 1))) (1 at d = 1), so a delay of d samples takes
    a = 1 / (m + 2d) <= 1 / (1 + 2d); the velocity filter's time constant (in samples) lags
    qd likewise. Measured at 1 kHz (nominal-clean, m = 1): delay 1 with 3: 10-20 s RMS
    0.0002 / 0.0005 rad (0.15 / 0.20 with 1); 65 536 counts and T_f = 2 ms with 3: 0.0023 /
    0.0031 (0.048 / 0.135 with 1)."""
    return sliding + 2.0 * delay + filter_samples
