"""The RMFC closed loop in plain vectorised NumPy: an independent reference, and the baseline of
the speed benchmark.

Written from `rmfc-spec.md` Sections 1-5 only (not from the CasADi build stage), so that a test
comparing the two right-hand sides checks both. Same state layout as the build stage:

    x = [q (n), qd (n), qM (n), qdM (n), theta_1 .. theta_n (each [beta (N); omega (N+1)]),
         vartheta (n)]

Rule order of the full grid: the Kronecker product of the per-input membership vectors in input
order [qbar_1..qbar_n, qdbar_1..qdbar_n], the first input varying slowest (C order, as
`np.einsum('a,b,c,d->abcd', ...).ravel()` gives); per-joint rule base: kron(A(qbar_i), A(qdbar_i)).

The plant is a callable argument `plant(q, qd, tau) -> qdd` (tau = applied torque plus
disturbance), e.g. `Dynamics.forward_dynamics` of the derive stage, or `TwoLinkArm`
(`rmfc_codegen.reference_twolink`, re-exported here), the textbook closed form of the paper arm
(an independent check of the derived model too).

Imports nothing of the production stages (build, fuzzy, generate, simulate): the configuration
only.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from rmfc_codegen.config import RMFCConfig
from rmfc_codegen.reference_twolink import GRAVITY as GRAVITY  # re-exported
from rmfc_codegen.reference_twolink import TwoLinkArm as TwoLinkArm  # re-exported

Plant = Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]


# --- plant ---------------------------------------------------------------------------------


def as_plant(plant: object) -> Plant:
    """Accept a `plant(q, qd, tau) -> qdd` callable or anything with `forward_dynamics`."""
    forward = getattr(plant, "forward_dynamics", plant)
    if not callable(forward):
        raise TypeError(f"plant must be callable or have forward_dynamics, got {type(plant)!r}")
    return forward


# --- fuzzy layer (eqs. 4-7, 15) ------------------------------------------------------------


def lyapunov_p(l1: float, l2: float, q_weight: float) -> np.ndarray:
    """P solving A^T P + P A = -Q for A = [[0, 1], [l1, l2]], Q = q_weight I (spec Section 3).

    Closed form of the 2x2 Lyapunov equation (3 linear equations in p11, p12, p22).
    """
    a = np.array(
        [
            [0.0, 2.0 * l1, 0.0],  # (1,1): 2 l1 p12 = -q
            [1.0, l2, l1],  # (1,2): p11 + l2 p12 + l1 p22 = 0
            [0.0, 2.0, 2.0 * l2],  # (2,2): 2 p12 + 2 l2 p22 = -q
        ]
    )
    p11, p12, p22 = np.linalg.solve(a, np.array([-q_weight, 0.0, -q_weight]))
    return np.array([[p11, p12], [p12, p22]])


def memberships(centres: np.ndarray, widths: np.ndarray, x: float) -> np.ndarray:
    """Gaussian labels of one input, exp(-(x - m)^2 / a) (eq. 4)."""
    return np.exp(-((x - centres) ** 2) / widths)


def kron_all(vectors: list[np.ndarray]) -> np.ndarray:
    """Firing strengths of the grid over these inputs: products of one label per input
    (eq. 5), as nested outer products, first input slowest."""
    return functools.reduce(np.multiply.outer, vectors).ravel()


def phi_of(mu: np.ndarray) -> np.ndarray:
    """mu_LR = sum_j mu_j sqrt(1/mu_j - 1) = sum_j sqrt(mu_j (1 - mu_j)) (after eq. 15),
    summed over the first axis (the rules)."""
    return np.sqrt(mu * (1.0 - mu)).sum(axis=0)


@dataclass(frozen=True)
class NumpyClosedLoop:
    """Everything the right-hand side needs, precomputed from an `RMFCConfig` (plain arrays)."""

    config: RMFCConfig
    plant: Plant
    n: int
    rules: int  # N per joint
    n_theta: int  # 2N + 1 per joint
    n_x: int
    centres: tuple[np.ndarray, ...]  # one per input [qbar_1..qbar_n, qdbar_1..qdbar_n]
    widths: tuple[np.ndarray, ...]
    l1: np.ndarray
    l2: np.ndarray
    amplitude: np.ndarray
    frequency: np.ndarray
    phase: np.ndarray
    pb: np.ndarray  # (n, 2): row i = b^T P_i, so s_i = pb_i . e_i
    r_inv: np.ndarray  # (n, 2N+1): R_i^-1 diagonal
    theta_lo: np.ndarray  # (n, 2N+1)
    theta_hi: np.ndarray
    vartheta_lo: np.ndarray  # (n,)
    vartheta_hi: np.ndarray
    d0: np.ndarray
    vartheta0: np.ndarray
    velocity_gain: np.ndarray  # (n, n), zero when the disturbance is off
    time_amplitude: np.ndarray
    time_frequency: float
    theta0: np.ndarray  # (n, 2N+1): the sigma-modification pulls theta toward it (eq. 24)

    # slices into x, as in the build stage
    @property
    def q(self) -> slice:
        return slice(0, self.n)

    @property
    def qd(self) -> slice:
        return slice(self.n, 2 * self.n)

    @property
    def qM(self) -> slice:  # noqa: N802 - paper name
        return slice(2 * self.n, 3 * self.n)

    @property
    def qdM(self) -> slice:  # noqa: N802 - paper name
        return slice(3 * self.n, 4 * self.n)

    @property
    def theta(self) -> slice:
        return slice(4 * self.n, 4 * self.n + self.n * self.n_theta)

    @property
    def vartheta(self) -> slice:
        return slice(self.n_x - self.n, self.n_x)

    def rhs(
        self, x: np.ndarray, t: float, noise: np.ndarray | None = None, theta0=None
    ) -> np.ndarray:
        return rhs(self, x, t, noise, theta0)

    def outputs(self, x: np.ndarray, t: float, noise: np.ndarray | None = None) -> np.ndarray:
        return outputs(self, x, t, noise)

    def initial_state(self, theta0: np.ndarray, vartheta0: np.ndarray | None = None) -> np.ndarray:
        return initial_state(self, theta0, vartheta0)


def make_closed_loop(
    config: RMFCConfig, plant: object, theta0: np.ndarray | None = None
) -> NumpyClosedLoop:
    """Precompute the constant arrays of the closed loop of `config` around `plant`.

    `theta0` (n(2N+1), joint-major) is the point the sigma-modification of eq. 24 pulls theta
    toward (the initial estimate, Remark 3); None means zeros.
    """
    n = config.n
    ad = config.adaptation
    if config.rule_base not in ("grid", "per-joint"):
        raise ValueError(f"rule_base must be 'grid' or 'per-joint', got {config.rule_base!r}")
    if len(config.labels) != 2 * n:
        raise ValueError(f"labels: need 2n = {2 * n} entries, got {len(config.labels)}")
    centres = tuple(np.asarray(lab.centres, float) for lab in config.labels)
    widths = tuple(np.asarray(lab.widths, float) for lab in config.labels)
    counts = [c.size for c in centres]
    if config.rule_base == "grid":
        rules = int(np.prod(counts))
    else:
        per_joint = {counts[i] * counts[n + i] for i in range(n)}
        if len(per_joint) != 1:
            raise ValueError("per-joint rule base: every joint needs the same number of rules")
        rules = per_joint.pop()
    n_theta = 2 * rules + 1
    ref = config.reference
    l1, l2 = np.asarray(ref.l1, float), np.asarray(ref.l2, float)
    pb = np.array([lyapunov_p(l1[i], l2[i], ad.q_weight[i])[1] for i in range(n)])
    r_inv = np.concatenate(
        [
            np.repeat(1.0 / np.asarray(ad.r_beta, float)[:, None], rules, axis=1),
            np.repeat(1.0 / np.asarray(ad.r_omega, float)[:, None], rules + 1, axis=1),
        ],
        axis=1,
    )
    beta_max = np.asarray(ad.beta_max, float)[:, None]
    theta_lo = np.concatenate(
        [
            np.repeat(-beta_max, rules, 1),
            np.repeat(np.asarray(ad.omega_min)[:, None], rules + 1, 1),
        ],
        axis=1,
    )
    theta_hi = np.concatenate(
        [np.repeat(beta_max, rules, 1), np.repeat(np.asarray(ad.omega_max)[:, None], rules + 1, 1)],
        axis=1,
    )
    theta0_arr = np.zeros((n, n_theta)) if theta0 is None else np.asarray(theta0, float)
    if theta0_arr.size != n * n_theta:
        raise ValueError(f"theta0: need n(2N+1) = {n * n_theta} entries, got {theta0_arr.size}")
    dist = config.disturbance
    on = 1.0 if dist.enabled else 0.0
    return NumpyClosedLoop(
        config=config,
        plant=as_plant(plant),
        n=n,
        rules=rules,
        n_theta=n_theta,
        n_x=4 * n + n * n_theta + n,
        centres=centres,
        widths=widths,
        l1=l1,
        l2=l2,
        amplitude=np.asarray(ref.amplitude, float),
        frequency=np.asarray(ref.frequency, float),
        phase=np.asarray(ref.phase, float),
        pb=pb,
        r_inv=r_inv,
        theta_lo=theta_lo,
        theta_hi=theta_hi,
        vartheta_lo=-np.asarray(ad.vartheta_max, float),
        vartheta_hi=np.asarray(ad.vartheta_max, float),
        d0=np.asarray(ad.d0, float),
        vartheta0=np.asarray(ad.vartheta0, float),
        velocity_gain=on * np.asarray(dist.velocity_gain, float),
        time_amplitude=on * np.asarray(dist.time_amplitude, float),
        time_frequency=float(dist.time_frequency),
        theta0=theta0_arr.reshape(n, n_theta),
    )


def firing(cl: NumpyClosedLoop, xbar: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(mu, phi): mu is N x n, column i the firing strengths joint i uses (eq. 5); phi (n).

    For the grid all joints share one column (returned as a broadcast view, no copy)."""
    n = cl.n
    per_input = [memberships(cl.centres[k], cl.widths[k], xbar[k]) for k in range(2 * n)]
    if cl.config.rule_base == "grid":
        mu1 = kron_all(per_input)
        return np.broadcast_to(mu1[:, None], (mu1.size, n)), np.full(n, phi_of(mu1))
    mu = np.stack([kron_all([per_input[i], per_input[n + i]]) for i in range(n)], axis=1)
    return mu, phi_of(mu)


def synthesis_input(cl: NumpyClosedLoop, xbar: np.ndarray, t: float) -> np.ndarray:
    """ell = L1 qbar + L2 qdbar + v(t) (eq. 14)."""
    n = cl.n
    v = cl.amplitude * np.sin(cl.frequency * t + cl.phase)
    return cl.l1 * xbar[:n] + cl.l2 * xbar[n:] + v


def _split(cl: NumpyClosedLoop, x: np.ndarray):
    theta = x[cl.theta].reshape(cl.n, cl.n_theta)
    return x[cl.q], x[cl.qd], x[cl.qM], x[cl.qdM], theta, x[cl.vartheta]


def _noise(cl: NumpyClosedLoop, noise: np.ndarray | None) -> np.ndarray:
    return np.zeros(2 * cl.n) if noise is None else np.asarray(noise, float)


@dataclass(frozen=True)
class _Terms:
    """The intermediate quantities of one evaluation (for rhs and outputs)."""

    mu: np.ndarray
    phi: np.ndarray
    s: np.ndarray
    varphi: np.ndarray
    fhat: np.ndarray
    ghat: np.ndarray
    tau: np.ndarray


def _terms(cl: NumpyClosedLoop, x: np.ndarray, t: float, noise: np.ndarray) -> _Terms:
    n, N = cl.n, cl.rules
    q, qd, qM, qdM, theta, vartheta = _split(cl, x)
    xbar = np.concatenate([q, qd]) + noise  # measured qbar, qdbar
    mu, phi = firing(cl, xbar)
    e_q, e_qd = xbar[:n] - qM, xbar[n:] - qdM
    s = cl.pb[:, 0] * e_q + cl.pb[:, 1] * e_qd  # s_i = b^T P_i e_i
    beta, omega = theta[:, :N], theta[:, N:]
    fhat = np.einsum("ij,ji->i", beta, mu)  # beta_i . mu_i
    ghat = np.einsum("ij,ji->i", omega[:, :N], mu) + omega[:, N]  # omega_i . [mu_i; 1]
    varphi = np.tanh(s * phi / cl.config.adaptation.eps)
    a_lr = varphi * vartheta
    tau = (synthesis_input(cl, xbar, t) - fhat - a_lr * phi) / ghat  # eq. 15
    return _Terms(mu=mu, phi=phi, s=s, varphi=varphi, fhat=fhat, ghat=ghat, tau=tau)


def project(raw: np.ndarray, value: np.ndarray, lo: np.ndarray, hi: np.ndarray, eps: float):
    """Component-wise smooth projection (eqs. 25, 27; spec Section 4): where a component is past
    its bound by `dist` and its raw derivative points further out, scale that derivative by
    1 - min(1, dist / eps). Inside the box, or pointing back in, it is left alone."""
    dist_out = np.where(raw > 0.0, np.maximum(value - hi, 0.0), np.maximum(lo - value, 0.0))
    return raw * (1.0 - np.minimum(1.0, dist_out / eps))


def disturbance(cl: NumpyClosedLoop, qd: np.ndarray, t: float) -> np.ndarray:
    """Delta of eq. 32 (true, not measured, joint rates)."""
    return cl.velocity_gain @ np.sin(qd) + cl.time_amplitude * np.sin(cl.time_frequency * t)


def rhs(
    cl: NumpyClosedLoop,
    x: np.ndarray,
    t: float,
    noise: np.ndarray | None = None,
    theta0: np.ndarray | None = None,
) -> np.ndarray:
    """xdot of the closed loop (plant eq. 1, reference eq. 3, control eq. 15, adaptation
    eqs. 24-28 with sigma-modification, dead zone and projection); noise = [n_p; n_v].
    `theta0` overrides the sigma-modification target of `cl` (the `p` input of the CasADi
    closed loop's rhs(x, t, noise, p))."""
    ad = cl.config.adaptation
    x = np.asarray(x, float)
    noise = _noise(cl, noise)
    q, qd, qM, qdM, theta, vartheta = _split(cl, x)
    anchor = cl.theta0 if theta0 is None else np.asarray(theta0, float).reshape(theta.shape)
    tr = _terms(cl, x, t, noise)

    qdd = cl.plant(q, qd, tr.tau + disturbance(cl, qd, t))
    qddM = cl.l1 * qM + cl.l2 * qdM + cl.amplitude * np.sin(cl.frequency * t + cl.phase)

    # Dead zone: no adaptation of joint i while s_i^2 <= d0_i^2 (eqs. 24, 26). Most of a run
    # sits inside it once tracking, so the big vectors are only formed for active joints.
    theta_dot = np.zeros_like(theta)
    vt_dot = np.zeros(cl.n)
    r_vt = np.asarray(ad.r_vartheta, float)
    for i in np.flatnonzero(tr.s**2 > cl.d0**2):
        mu_i = tr.mu[:, i]
        # w_i = [mu_i; mu'_i tau_i] (eq. 22);
        # raw theta_dot_i = R_i^-1 (w_i s_i - sigma1 (theta_i - theta0_i))  (eq. 24)
        w = np.concatenate([mu_i, mu_i * tr.tau[i], [tr.tau[i]]])
        raw = cl.r_inv[i] * (w * tr.s[i] - ad.sigma1 * (theta[i] - anchor[i]))
        theta_dot[i] = project(raw, theta[i], cl.theta_lo[i], cl.theta_hi[i], ad.eps_theta)
        # raw vartheta_dot_i = (phi varphi_i s_i - sigma2 (vartheta_i - vartheta0_i)) / r_i
        # (eqs. 26, 28)
        raw_vt = (
            tr.phi[i] * tr.varphi[i] * tr.s[i] - ad.sigma2 * (vartheta[i] - cl.vartheta0[i])
        ) / r_vt[i]
        vt_dot[i] = project(
            np.array([raw_vt]),
            vartheta[i : i + 1],
            cl.vartheta_lo[i],
            cl.vartheta_hi[i],
            ad.eps_theta,
        )[0]
    return np.concatenate([qd, qdd, qdM, qddM, theta_dot.ravel(), vt_dot])


def box_violation(cl: NumpyClosedLoop, x: np.ndarray) -> float:
    """Largest distance of any adaptive parameter (theta, vartheta) outside its box (0 inside)."""
    _, _, _, _, theta, vartheta = _split(cl, np.asarray(x, float))
    d_theta = np.maximum(np.maximum(theta - cl.theta_hi, cl.theta_lo - theta), 0.0).max()
    d_vt = np.maximum(np.maximum(vartheta - cl.vartheta_hi, cl.vartheta_lo - vartheta), 0.0).max()
    return float(max(d_theta, d_vt))


def outputs(cl: NumpyClosedLoop, x: np.ndarray, t: float, noise: np.ndarray | None = None):
    """y = [tau (n); ghat (n); box_violation (1)]."""
    tr = _terms(cl, np.asarray(x, float), t, _noise(cl, noise))
    return np.concatenate([tr.tau, tr.ghat, [box_violation(cl, x)]])


def initial_state(
    cl: NumpyClosedLoop, theta0: np.ndarray, vartheta0: np.ndarray | None = None
) -> np.ndarray:
    """x(0): plant and reference model at the configured start (q(0) = qM(0), spec Section 2),
    theta(0) = theta0, vartheta(0) = vartheta0 (default: config.adaptation.vartheta0)."""
    ref = cl.config.reference
    theta0 = np.asarray(theta0, float).ravel()
    if theta0.size != cl.n * cl.n_theta:
        raise ValueError(f"theta0: need n(2N+1) = {cl.n * cl.n_theta} entries, got {theta0.size}")
    vt0 = cl.vartheta0 if vartheta0 is None else np.asarray(vartheta0, float)
    q0, qd0 = np.asarray(ref.q0, float), np.asarray(ref.qd0, float)
    return np.concatenate([q0, qd0, q0, qd0, theta0, vt0])


@dataclass(frozen=True)
class NumpyTrajectory:
    """Same fields as `rmfc_codegen.simulate.Trajectory`."""

    t: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    qM: np.ndarray  # noqa: N815 - paper name
    qdM: np.ndarray  # noqa: N815 - paper name
    tau: np.ndarray
    ghat: np.ndarray
    vartheta: np.ndarray
    box_violation_max: float
    theta_final: np.ndarray
    x_final: np.ndarray


def held_noise(cl: NumpyClosedLoop, noise_samples: np.ndarray | None, t: float) -> np.ndarray:
    """Sample k of noise_samples is held on [k period, (k+1) period) (zero if None)."""
    if noise_samples is None:
        return np.zeros(2 * cl.n)
    k = int(math.floor(t / cl.config.noise.period + 1e-9))
    return noise_samples[min(k, len(noise_samples) - 1)]


def simulate_numpy(
    cl: NumpyClosedLoop,
    x0: np.ndarray,
    horizon: float,
    step: float,
    *,
    noise_samples: np.ndarray | None = None,
    output_every: int = 1,
) -> NumpyTrajectory:
    """Fixed-step classical RK4 of `rhs`, a plain Python loop; the noise is constant over each
    step (the noise period is a whole multiple of the step, so a step never straddles two
    samples). Outputs at t = 0, output_every*step, ... ."""
    steps = int(round(horizon / step))
    if steps < 1 or abs(steps * step - horizon) > 1e-9 * max(1.0, horizon):
        raise ValueError(f"horizon {horizon} must be a positive whole multiple of step {step}")
    if noise_samples is not None:
        ratio = cl.config.noise.period / step
        if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
            raise ValueError(
                f"noise.period {cl.config.noise.period} must be a whole multiple of step {step}"
            )
        noise_samples = np.asarray(noise_samples, float)
    n = cl.n
    x = np.asarray(x0, float).copy()
    rows = []
    vmax = box_violation(cl, x)

    def record(k: int, x: np.ndarray) -> None:
        t = k * step
        y = outputs(cl, x, t, held_noise(cl, noise_samples, t))
        rows.append((t, x[: 4 * n].copy(), y[: 2 * n], x[cl.vartheta].copy()))

    for k in range(steps):
        if k % output_every == 0:
            record(k, x)
        t = k * step
        nz = held_noise(cl, noise_samples, t + 0.5 * step)
        k1 = rhs(cl, x, t, nz)
        k2 = rhs(cl, x + 0.5 * step * k1, t + 0.5 * step, nz)
        k3 = rhs(cl, x + 0.5 * step * k2, t + 0.5 * step, nz)
        k4 = rhs(cl, x + step * k3, t + step, nz)
        x = x + (step / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        vmax = max(vmax, box_violation(cl, x))
    if steps % output_every == 0:
        record(steps, x)
    t = np.array([r[0] for r in rows])
    s = np.array([r[1] for r in rows])
    y = np.array([r[2] for r in rows])
    return NumpyTrajectory(
        t=t,
        q=s[:, :n],
        qd=s[:, n : 2 * n],
        qM=s[:, 2 * n : 3 * n],
        qdM=s[:, 3 * n :],
        tau=y[:, :n],
        ghat=y[:, n:],
        vartheta=np.array([r[3] for r in rows]),
        box_violation_max=float(vmax),
        theta_final=x[cl.theta].copy(),
        x_final=x,
    )
