"""Initial adaptive parameters theta0 (spec Section 6; paper Section V and Remark 4).

- `random_theta0`: no model. beta ~ U(-10, 10), omega ~ U(0, 2), then clipped into the box
  [-beta_max, beta_max] x [omega_min, omega_max] (the clip is this project's reading: an
  unclipped omega0 ~ U(0, 2) makes ghat ~20x the true g_1 and joint 1 never tracks).
- `nominal_theta0`: a nominal model (H0, C0, g0) is known. Least squares of f0_i and
  g0_i = [H0^-1]_ii at 32 training points on and near the reference trajectory, subject to
  the box, as a CasADi NLP (ipopt), with a small Tikhonov regulariser toward a prior theta
  (default: the neutral guess beta = 0, omega mid-box) because N >> 32 makes it
  underdetermined.

theta is joint-major, n(2N+1) entries: [beta_1 (N); omega_1 (N+1); beta_2; omega_2; ...].
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import casadi as ca
import numpy as np

from rmfc_codegen.config import RMFCConfig
from rmfc_codegen.fuzzy import firing_values

BETA_RANGE = (-10.0, 10.0)  # paper Section V: beta uniform in (-10, 10)
OMEGA_RANGE = (0.0, 2.0)  # paper Section V: omega uniform in (0, 2)


def rule_count(config: RMFCConfig) -> int:
    """N, the rules of each joint: K^(2n) for the grid, K_q K_qd per joint otherwise."""
    counts = [lab.count for lab in config.labels]
    if len(counts) != 2 * config.n:
        raise ValueError(f"labels: need 2n = {2 * config.n} entries, got {len(counts)}")
    if config.rule_base == "grid":
        return math.prod(counts)
    if config.rule_base == "per-joint":
        per = {counts[i] * counts[config.n + i] for i in range(config.n)}
        if len(per) != 1:
            raise ValueError("per-joint rule base: every joint needs the same number of rules")
        return per.pop()
    raise ValueError(f"rule_base must be 'grid' or 'per-joint', got {config.rule_base!r}")


def box_bounds(config: RMFCConfig) -> tuple[np.ndarray, np.ndarray]:
    """(lower, upper) of the box M_theta for the whole joint-major theta vector."""
    ad = config.adaptation
    n, N = config.n, rule_count(config)
    lo, hi = [], []
    for i in range(n):
        lo += [np.full(N, -ad.beta_max[i]), np.full(N + 1, ad.omega_min[i])]
        hi += [np.full(N, ad.beta_max[i]), np.full(N + 1, ad.omega_max[i])]
    return np.concatenate(lo), np.concatenate(hi)


def random_theta0(config: RMFCConfig, seed: int) -> np.ndarray:
    """theta0 without a model (paper Section V): beta ~ U(-10, 10), omega ~ U(0, 2), drawn
    joint by joint (beta_1, omega_1, beta_2, ...) from np.random.default_rng(seed), then
    clipped into the box."""
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    n, N = config.n, rule_count(config)
    rng = np.random.default_rng(int(seed))
    parts = []
    for _ in range(n):
        parts.append(rng.uniform(*BETA_RANGE, size=N))
        parts.append(rng.uniform(*OMEGA_RANGE, size=N + 1))
    lo, hi = box_bounds(config)
    return np.clip(np.concatenate(parts), lo, hi)


# --- nominal-model least squares (Remark 4) --------------------------------------------------

TRAINING_POINTS = 32  # paper Section V
TRAINING_WINDOW = 10.0  # s: one common period of v1 (2.5 s) and v2 (2 s), transient included
TRAINING_SPREAD = (0.1, 0.2)  # "near" points: N(0, 0.1 rad) on q, N(0, 0.2 rad/s) on qd
REGULARISER = 1e-3  # lambda of the Tikhonov term (module docstring of nominal_theta0)


def reference_trajectory(config: RMFCConfig, times: np.ndarray, step: float = 1e-3):
    """(qM, qdM) of the reference model (eq. 3) at `times` (s, ascending, >= 0), by RK4 at
    `step` from the configured start (the model is linear and smooth: 1 ms is exact to
    ~1e-12 here). Returns two arrays of shape (len(times), n)."""
    ref = config.reference
    times = np.asarray(times, float)
    if times.ndim != 1 or np.any(times < 0) or np.any(np.diff(times) < 0):
        raise ValueError("times must be a 1-D ascending array of non-negative seconds")
    l1, l2 = np.asarray(ref.l1, float), np.asarray(ref.l2, float)
    amp, freq, ph = (np.asarray(a, float) for a in (ref.amplitude, ref.frequency, ref.phase))

    def f(t: float, y: np.ndarray) -> np.ndarray:
        q, qd = y
        return np.array([qd, l1 * q + l2 * qd + amp * np.sin(freq * t + ph)])

    y = np.array([ref.q0, ref.qd0], float)
    t, out_q, out_qd = 0.0, [], []
    for target in times:
        while t < target - 1e-12:
            h = min(step, target - t)
            k1 = f(t, y)
            k2 = f(t + h / 2, y + h / 2 * k1)
            k3 = f(t + h / 2, y + h / 2 * k2)
            k4 = f(t + h, y + h * k3)
            y = y + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
            t += h
        out_q.append(y[0].copy())
        out_qd.append(y[1].copy())
    return np.array(out_q), np.array(out_qd)


def training_points(
    config: RMFCConfig,
    count: int = TRAINING_POINTS,
    seed: int = 0,
    window: float = TRAINING_WINDOW,
    spread: tuple[float, float] = TRAINING_SPREAD,
) -> np.ndarray:
    """`count` training states x_k = [q; qd] (count x 2n) on and near the reference trajectory.

    Half lie ON it, at t = (k + 1/2) window / (count/2), k = 0.., i.e. evenly over the first
    `window` seconds (default 10 s: the transient from q(0) and one full common period of
    v1 and v2, after which the reference repeats). The other half lie NEAR it: the reference
    state at the midway times plus seeded Gaussian offsets of standard deviation spread[0]
    (rad) on q and spread[1] (rad/s) on qd, so the fit also sees states the arm passes while
    it has not yet converged.
    """
    if isinstance(count, bool) or not isinstance(count, int) or count < 2 or count % 2:
        raise ValueError(f"count must be an even integer >= 2, got {count!r}")
    if not window > 0:
        raise ValueError(f"window must be > 0 s, got {window!r}")
    if len(spread) != 2 or min(spread) < 0:
        raise ValueError(f"spread must be two non-negative standard deviations, got {spread!r}")
    half = count // 2
    dt = window / half
    t_on = (np.arange(half) + 0.5) * dt
    t_near = np.arange(half) * dt + dt  # midway between successive on-trajectory points
    times = np.sort(np.concatenate([t_on, t_near]))
    q, qd = reference_trajectory(config, times)
    x = np.concatenate([q, qd], axis=1)
    near = np.isin(times, t_near)
    rng = np.random.default_rng(seed)
    n = config.n
    sd = np.concatenate([np.full(n, spread[0]), np.full(n, spread[1])])
    x[near] += rng.normal(size=(int(near.sum()), 2 * n)) * sd
    return x


def firing_matrix(config: RMFCConfig, points: np.ndarray) -> np.ndarray:
    """mu of each joint at each point: array (n, K, N) (eq. 5), evaluated by the
    controller's own firing strengths (`fuzzy.firing_values`), so the fit sees the numbers
    the controller will compute."""
    rule_count(config)  # checks the labels and the rule base
    return firing_values(config, points)


def nominal_targets(nominal: object, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(f0, g0) at each point (K x n each): f0 = H0^-1 (-C0 qd - g0), g0_i = [H0^-1]_ii
    (eq. 2 with the nominal model, no disturbance)."""
    for name in ("mass_matrix", "coriolis", "gravity"):
        if not callable(getattr(nominal, name, None)):
            raise TypeError(f"nominal model needs a NumPy method {name}() (derive.Dynamics)")
    n = points.shape[1] // 2
    f0, g0 = [], []
    for x in points:
        q, qd = x[:n], x[n:]
        H = np.asarray(nominal.mass_matrix(q), float)
        Hinv = np.linalg.inv(H)  # small n x n, needed whole: its diagonal is g0
        f0.append(Hinv @ (-np.asarray(nominal.coriolis(q, qd)) - np.asarray(nominal.gravity(q))))
        g0.append(np.diag(Hinv))
    return np.array(f0), np.array(g0)


@dataclass(frozen=True)
class FitReport:
    """Outcome of `nominal_theta0`: residual RMS at the training points per joint, solver."""

    rms_f: tuple[float, ...]
    rms_g: tuple[float, ...]
    status: str
    success: bool
    iterations: int
    regulariser: float
    points: int


def neutral_theta(config: RMFCConfig) -> np.ndarray:
    """A neutral guess: beta = 0 and omega at the middle of its box."""
    lo, hi = box_bounds(config)
    n, N = config.n, rule_count(config)
    mid = 0.5 * (lo + hi)
    mid = mid.reshape(n, 2 * N + 1)
    mid[:, :N] = 0.0
    return mid.ravel()


def nominal_theta0(
    config: RMFCConfig,
    nominal: object,
    *,
    seed: int = 0,
    prior: str | np.ndarray = "neutral",
    regulariser: float = REGULARISER,
    points: np.ndarray | None = None,
    targets: tuple[np.ndarray, np.ndarray] | None = None,
    tol: float = 1e-10,
) -> tuple[np.ndarray, FitReport]:
    """theta0 from a nominal model (Remark 4, spec Section 6): for every joint i

        min  sum_k (f0_i(x_k) - beta_i . mu(x_k))^2 + sum_k (g0_i(x_k) - omega_i . mu'(x_k))^2
             + lambda (|beta_i - beta_p|^2 + |omega_i - omega_p|^2)
        s.t. -beta_max <= beta_i <= beta_max,  omega_min <= omega_i <= omega_max

    over the training points x_k of `training_points(config, seed=seed)` (or `points`).

    The regulariser: N >> 32, so the plain least squares has a whole affine space of
    minimisers; the Tikhonov term picks the one closest to the prior theta_p. lambda is
    dimensionless against mu^2 (mu <= 1): data directions with singular value sigma >>
    sqrt(lambda) ~ 0.03 are fitted (the residual shrinks by lambda / (sigma^2 + lambda)), the
    rest of theta stays at the prior. Since the solution is linear in the targets, one lambda
    suits f (rad/s^2) and g (1/(kg m^2)) alike. prior "neutral" (default) is beta = 0 and
    omega at the middle of its box: where the 32 points say nothing, assume nothing (the
    paper runs tracked better with it than with the random start as prior: 10-20 s RMS
    (0.0017, 0.0035) vs (0.0102, 0.0056) rad without noise at 1/8 ms); "random" is
    `random_theta0(config, seed)` (the model then only corrects the no-model start near the
    path); or an explicit theta vector.

    Solved as one CasADi NLP (ipopt) with the residuals lifted into equality constraints
    (r = A theta - y), so the Hessian is diagonal and the constraint Jacobian is the K x N
    firing matrix: no dense N x N Hessian is ever formed.
    `targets` = (f0, g0) (K x n each) replaces the nominal model (for tests).
    """
    n, N = config.n, rule_count(config)
    if not (
        isinstance(regulariser, (int, float)) and regulariser > 0 and math.isfinite(regulariser)
    ):
        raise ValueError(f"regulariser must be a positive finite number, got {regulariser!r}")
    x_train = training_points(config, seed=seed) if points is None else np.asarray(points, float)
    if x_train.ndim != 2 or x_train.shape[1] != 2 * n or len(x_train) < 1:
        raise ValueError(f"points must be an array K x 2n = K x {2 * n}, got {x_train.shape}")
    if targets is None:
        f0, g0 = nominal_targets(nominal, x_train)
    else:
        f0, g0 = (np.asarray(a, float) for a in targets)
    if f0.shape != (len(x_train), n) or g0.shape != (len(x_train), n):
        raise ValueError(f"targets must be two arrays K x n = {len(x_train)} x {n}")
    if not (np.all(np.isfinite(f0)) and np.all(np.isfinite(g0))):
        raise ValueError("nominal model gives non-finite f0 or g0 at a training point")
    if isinstance(prior, str):
        if prior == "random":
            theta_p = random_theta0(config, seed)
        elif prior == "neutral":
            theta_p = neutral_theta(config)
        else:
            raise ValueError(f"prior must be 'random', 'neutral' or an array, got {prior!r}")
    else:
        theta_p = np.asarray(prior, float).ravel()
        if theta_p.size != n * (2 * N + 1):
            raise ValueError(f"prior: need n(2N+1) = {n * (2 * N + 1)} entries, got {theta_p.size}")
    lo, hi = box_bounds(config)
    mu = firing_matrix(config, x_train)  # (n, K, N)
    K = len(x_train)

    theta = ca.MX.sym("theta", n * (2 * N + 1))
    resid = ca.MX.sym("r", n * 2 * K)
    cons, obj = [], 0
    for i in range(n):
        base = i * (2 * N + 1)
        beta = theta[base : base + N]
        omega = theta[base + N : base + 2 * N + 1]
        a_f = ca.DM(mu[i])
        a_g = ca.DM(np.concatenate([mu[i], np.ones((K, 1))], axis=1))
        r_f = resid[2 * K * i : 2 * K * i + K]
        r_g = resid[2 * K * i + K : 2 * K * (i + 1)]
        cons += [ca.mtimes(a_f, beta) - f0[:, i] - r_f, ca.mtimes(a_g, omega) - g0[:, i] - r_g]
    d = theta - theta_p
    obj = ca.sumsqr(resid) + regulariser * ca.sumsqr(d)
    nlp = {"x": ca.vertcat(theta, resid), "f": obj, "g": ca.vertcat(*cons)}
    opts = {
        "ipopt.print_level": 0,
        "print_time": False,
        "ipopt.sb": "yes",
        "ipopt.tol": tol,
        "ipopt.max_iter": 500,
    }
    solver = ca.nlpsol("nominal_theta0", "ipopt", nlp, opts)
    x0 = np.concatenate([np.clip(theta_p, lo, hi), np.zeros(n * 2 * K)])
    sol = solver(
        x0=x0,
        lbx=np.concatenate([lo, np.full(n * 2 * K, -np.inf)]),
        ubx=np.concatenate([hi, np.full(n * 2 * K, np.inf)]),
        lbg=0,
        ubg=0,
    )
    stats = solver.stats()
    theta0 = np.clip(np.asarray(sol["x"]).ravel()[: n * (2 * N + 1)], lo, hi)
    th = theta0.reshape(n, 2 * N + 1)
    rms_f = tuple(float(np.sqrt(np.mean((mu[i] @ th[i, :N] - f0[:, i]) ** 2))) for i in range(n))
    rms_g = tuple(
        float(np.sqrt(np.mean((mu[i] @ th[i, N : 2 * N] + th[i, 2 * N] - g0[:, i]) ** 2)))
        for i in range(n)
    )
    report = FitReport(
        rms_f=rms_f,
        rms_g=rms_g,
        status=str(stats.get("return_status", "unknown")),
        success=bool(stats.get("success", False)),
        iterations=int(stats.get("iter_count", -1)),
        regulariser=float(regulariser),
        points=K,
    )
    return theta0, report
