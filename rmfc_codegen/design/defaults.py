"""The RMFC configuration of an arbitrary arm: labels, open parameters and step from the
arm's own model along its reference path (spec Section 4's recipe).

The arm's model plays the paper's *nominal* model (Remark 4 allows the designer to use it):
1. Labels: K Gaussians per input (eq. 4), evenly spread over the range q_M (or qd_M) sweeps
   along the reference path plus LABEL_MARGIN, neighbours crossing at 1/2.
2. The open parameters: omega box from g_i = [H^-1]_ii, vartheta0 from the uncertainty
   |z_i| / phi (Assumption 1), d0 from the noise box (dead zone of eqs. 24-28), beta_max from
   f_i, and the disturbance of eq. 32's kind scaled to the arm's computed torque.
3. The integration step (`default_step`) and a random theta0 over the box
   (`random_theta0_in_box`).
4. Where the reference swings (`design_centres`): the middle of a joint's range where 0 is
   too close to a limit (`reference.reference_centres`), and away from a configuration in
   which two joints move the arm alike (COUPLING_LIMIT).
`design_numbers` gives the numbers behind the paper arm's own open-parameter defaults.
Firing strengths are evaluated by the production implementation (`fuzzy.firing_values`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any

import casadi as ca
import numpy as np

import derive
from rmfc_codegen import fuzzy, initialise, laws
from rmfc_codegen.build import lyapunov_matrices
from rmfc_codegen.config import (
    Adaptation,
    Disturbance,
    Labels,
    Noise,
    ReferenceModel,
    RMFCConfig,
    paper_config,
    validate_config,
)
from rmfc_codegen.design.reference import (
    LIMIT_MARGIN,
    PATH_HORIZON,
    ReferencePath,
    check_reference,
    default_reference,
    joint_ranges,
    reference_centres,
    reference_path,
)
from rmfc_codegen.errors import ArmSetupError

DEFAULT_LABELS = 5  # K per input (paper)
LABEL_MARGIN = 1.3  # labels span 1.3x what the reference sweeps (transients, noise)
MIN_SPAN = (0.05, 0.1)  # rad (or m) and rad/s: the smallest half span of the labels
# Open parameters (spec Section 4, "what mattered"): factors of the recipe.
OMEGA_MAX_FACTOR = 1.75  # omega_max = 1.75 max g_i / min (1 + sum mu)
OMEGA_MIN_FRACTION = 0.05  # omega_min = omega_max / 20
VARTHETA_FACTOR = 1.35  # vartheta0 = 1.35 max |z_i| / phi
VARTHETA_MAX_FACTOR = 4.0
D0_FACTOR = 1.2  # d0 = 1.2 max |b^T P n| over the noise box
BETA_MAX_FACTOR = 10.0  # beta_max = max(BETA_MAX_FLOOR, 10 max |f_i|): a safety bound only
BETA_MAX_FLOOR = 100.0  # the paper's beta_max
R_BETA = 0.02  # paper: 0.01, 0.025
# r_omega = kappa / omega_max^2: the paper's R_omega keeps omega nearly still (spec Section 4:
# ~1e-3 per s); kappa is the paper's (267, 3578 for its arm) rounded up to keep it so.
R_OMEGA_KAPPA = 1e4
DISTURBANCE_FRACTION = (0.04, 0.02, 0.01)  # of max |tau*_i|: own sin(qd_i), others, sin(t)
# The paper arm's robust_size (grid, its open parameters) is ~104 rad/s^2; at 0.25 ms:
STEP_BUDGET = 0.026
STEP_CHOICES = (5e-4, 2.5e-4, 2e-4, 1.25e-4, 1e-4, 5e-5, 2.5e-5, 1e-5)  # all divide 1 ms
MAX_GRID_INPUTS = 6  # full grid allowed up to n = 3 (2n = 6 inputs)
# The largest correlation |G_ij| / sqrt(G_ii G_jj) of the design model's G = H^-1 the default
# reference may pass through (`design_centres`). Near 1 two joints drive nearly the same
# motion (Panda joints 1 and 3 when joint 2 is at 0: their axes align) and the per-joint
# controllers fight over the light mode between them. Measured at 1 kHz with the implicit
# step, a 1 kg payload and the per-joint rules: UR3/5/10 0.86-0.92 along their default
# references (10-20 s RMS < 0.004 rad); Panda 0.987 (joints 1 and 3: 0.058 and 0.035 rad,
# torque at the limit), 0.91 with joint 2 swinging about -1.1 rad (every joint < 0.02 rad).
COUPLING_LIMIT = 0.95
COUPLING_STEP = 0.05  # s between the reference samples `design_centres` looks at


# --- labels --------------------------------------------------------------------------------


def spread_labels(half_span: float, count: int) -> Labels:
    """`count` Gaussians evenly over [-half_span, half_span], neighbours crossing at 1/2:
    exp(-(h/2)^2 / a) = 1/2 for spacing h, i.e. a = (h/2)^2 / ln 2 (paper: spacing ~0.9,
    a = 0.25 ~ 0.29). One label: centred at 0 with a = half_span^2."""
    if count == 1:
        return Labels(centres=(0.0,), widths=(half_span * half_span,))
    centres = np.linspace(-half_span, half_span, count)
    spacing = 2 * half_span / (count - 1)
    width = (spacing / 2) ** 2 / math.log(2)
    return Labels(centres=tuple(float(c) + 0.0 for c in centres), widths=(width,) * count)


def default_labels(path: ReferencePath, count: int) -> tuple[Labels, ...]:
    """Labels for [qbar_1..qbar_n, qdbar_1..qdbar_n] over what the reference sweeps."""
    if isinstance(count, bool) or not isinstance(count, int) or count < 1:
        raise ArmSetupError(f"--labels = {count!r}: must be an integer >= 1")
    spans = [np.abs(path.qM).max(axis=0), np.abs(path.qdM).max(axis=0)]
    out = []
    for which, span in enumerate(spans):
        for s in span:
            out.append(spread_labels(max(LABEL_MARGIN * float(s), MIN_SPAN[which]), count))
    return tuple(out)


def rules_per_joint(rule_base: str, n: int, count: int) -> int:
    """N: K^(2n) for the full grid, K^2 per joint."""
    return count ** (2 * n) if rule_base == "grid" else count**2


def check_rule_base(rule_base: str, n: int, count: int) -> None:
    """Refuse a full grid that cannot be built (n > 3): it has K^(2n) rules per joint."""
    if rule_base not in ("grid", "per-joint"):
        raise ArmSetupError(f"--rule-base = {rule_base!r}: must be grid or per-joint")
    if rule_base == "grid" and 2 * n > MAX_GRID_INPUTS:
        N = rules_per_joint("grid", n, count)
        raise ArmSetupError(
            f"--rule-base grid: n = {n} joints with K = {count} labels per input gives "
            f"N = K^(2n) = {N:,} rules per joint ({n * (2 * N + 1):,} adaptive parameters): "
            "the full grid is limited to n <= 3; use --rule-base per-joint "
            f"(N = K^2 = {count * count} rules per joint)")


def firing_sums(config: RMFCConfig, xs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(sum_j mu_j, phi) per joint at each state of xs (K x 2n): arrays K x n (eq. 5 and
    mu_LR after eq. 15, by the production firing strengths)."""
    mu = fuzzy.firing_values(config, np.asarray(xs, dtype=float))  # (n, K, N)
    sums = mu.sum(axis=2).T
    phis = np.sqrt(np.clip(mu * (1 - mu), 0, None)).sum(axis=2).T
    return sums, phis


# --- the arm's model along the path --------------------------------------------------------


@dataclass(frozen=True)
class PathFacts:
    """The arm's model along the reference path (each K x n): g_i = [H^-1]_ii, the drift
    f = H^-1 (-C qd - g), the computed torque tau* = H qdd_M + C qd + g, and the part z of
    qdd_i = f_i + g_i tau_i + z_i a decentralised controller cannot see (coupling through
    the off-diagonal H^-1 and the disturbance)."""

    g: np.ndarray
    f: np.ndarray
    tau: np.ndarray
    z: np.ndarray


def path_facts(dynamics: Any, path: ReferencePath, dist: Disturbance | None = None
               ) -> PathFacts:
    """`PathFacts` of a derive Dynamics along `path` (disturbance of eq. 32 if given): its
    H, C qd and g Functions mapped over every path sample at once (CasADi `map`), then
    batched NumPy (n <= 6: the whole inverse of H is needed, its diagonal is g)."""
    count, n = path.qM.shape
    q, qd = path.qM.T, path.qdM.T  # n x K, the columns CasADi's map takes

    def mapped(fn: ca.Function, *args: np.ndarray) -> np.ndarray:
        return np.asarray(fn.map(count)(*args), dtype=float)

    h = mapped(dynamics.H, q).reshape(n, count, n).transpose(1, 0, 2)  # K x n x n
    bias = (mapped(dynamics.Cqd, q, qd) + mapped(dynamics.g, q)).T  # K x n
    h_inv = np.linalg.inv(h)
    tau = np.einsum("kij,kj->ki", h, path.qddM) + bias
    delta = np.zeros((count, n))
    if dist is not None and dist.enabled:  # eq. 32, the production expression
        qs, ts = ca.MX.sym("qd", n), ca.MX.sym("t")
        eq32 = ca.Function("eq32", [qs, ts], [laws.disturbance(qs, ts, dist, n)])
        delta = mapped(eq32, qd, path.t[None, :]).T
    g = np.diagonal(h_inv, axis1=1, axis2=2).copy()
    off = h_inv - g[:, :, None] * np.eye(n)
    f = -np.einsum("kij,kj->ki", h_inv, bias)
    z = np.einsum("kij,kj->ki", off, tau) + np.einsum("kij,kj->ki", h_inv, delta)
    return PathFacts(g, f, tau, z)


def default_disturbance(facts: PathFacts) -> Disturbance:
    """Eq. 32's kind for any arm: Delta_i = a_i sin(qd_i) + b_i sum_{j != i} sin(qd_j)
    + c_i sin(t), with a, b, c the DISTURBANCE_FRACTION of max |tau*_i| along the path
    (the paper's is 4-13 % of its arm's torques)."""
    scale = np.abs(facts.tau).max(axis=0)
    n = len(scale)
    own, other, timed = DISTURBANCE_FRACTION
    gain = tuple(tuple(float((own if i == j else other) * scale[i]) for j in range(n))
                 for i in range(n))
    return Disturbance(velocity_gain=gain, time_amplitude=tuple(float(timed * s) for s in scale),
                       time_frequency=1.0, enabled=True)


def default_adaptation(config: RMFCConfig, path: ReferencePath, facts: PathFacts,
                       noise: Noise, vartheta_factor: float = VARTHETA_FACTOR) -> Adaptation:
    """The open parameters by spec Section 4's recipe, from the model along the path.

    omega_max_i = 1.75 max g_i / min (1 + sum mu) (so ghat_i can reach g_i everywhere),
    omega_min_i = omega_max_i / 20, eps_theta = omega_min / 2 (so omega_min > eps_theta);
    vartheta0_i = 1.35 max |z_i| / phi, vartheta_max = 4 vartheta0; d0_i = 1.2 max |b^T P n|
    over the noise box; beta_max_i = max(100, 10 max |f_i|); r_omega_i = 1e4 / omega_max_i^2
    (omega nearly still, as with the paper's R_omega); r_beta = 0.02; the paper's Q, sigma1,
    sigma2 and eps. `vartheta_factor` replaces the 1.35: under measurement noise the
    per-joint controllers need more (UR5-like arm, paper noise box: the lightest wrist joint
    loses track at 1.35 and tracks at 4)."""
    base = Adaptation()
    n = config.n
    xs = np.concatenate([path.qM, path.qdM], axis=1)
    sums, phis = firing_sums(config, xs)
    omega_max = OMEGA_MAX_FACTOR * facts.g.max(axis=0) / (1.0 + sums).min(axis=0)
    omega_min = OMEGA_MIN_FRACTION * omega_max
    eps_theta = float(0.5 * omega_min.min())
    vartheta0 = vartheta_factor * (np.abs(facts.z) / np.maximum(phis, 1e-3)).max(axis=0)
    vartheta0 = np.maximum(vartheta0, 1e-3)  # a decoupled arm still gets a robust term
    cfg = replace(config, adaptation=replace(base, q_weight=(base.q_weight[0],) * n))
    p = lyapunov_matrices(cfg)
    noise_size = max(abs(noise.low), abs(noise.high))
    d0 = D0_FACTOR * (np.abs(p[:, 1, 0]) + np.abs(p[:, 1, 1])) * noise_size
    beta_max = np.maximum(BETA_MAX_FLOOR, BETA_MAX_FACTOR * np.abs(facts.f).max(axis=0))
    return Adaptation(
        q_weight=(base.q_weight[0],) * n, sigma1=base.sigma1, sigma2=base.sigma2,
        eps=base.eps, r_beta=(R_BETA,) * n,
        r_omega=tuple(float(R_OMEGA_KAPPA / w**2) for w in omega_max),
        r_vartheta=(1.0,) * n, d0=_floats(d0), eps_theta=eps_theta,
        beta_max=_floats(beta_max), omega_min=_floats(omega_min), omega_max=_floats(omega_max),
        vartheta0=_floats(vartheta0), vartheta_max=_floats(VARTHETA_MAX_FACTOR * vartheta0),
    )


def _floats(a: np.ndarray) -> tuple[float, ...]:
    return tuple(float(v) for v in a)


def robust_size(config: RMFCConfig, path: ReferencePath) -> float:
    """max_i vartheta0_i max phi_i (rad/s^2 once divided by ghat ~ g): the size of the robust
    term, whose chatter across the boundary layer of tanh(s phi / eps) dominates RK4's step
    error (spec Section 4: about half of the paper arm's residual was step error)."""
    _, phis = firing_sums(config, np.concatenate([path.qM, path.qdM], axis=1))
    return float(np.max(np.asarray(config.adaptation.vartheta0) * phis.max(axis=0)))


def default_step(config: RMFCConfig, path: ReferencePath) -> float:
    """The largest of STEP_CHOICES (all divide the 1 ms noise period) with
    step * robust_size <= STEP_BUDGET: the paper arm's value at `rmfc paper`'s step-converged
    0.25 ms. Why not a step from the boundary layer's pole: inside |s phi| < eps the robust
    term's gain vartheta phi^2 P_22 / eps is 1e5-1e6 /s, beyond any practical RK4 step, and
    RK4 does not diverge on it (tanh saturates): s chatters across the layer instead, with
    an amplitude proportional to step * robust_size. `--step` overrides; check convergence
    in the step for a new arm."""
    size = robust_size(config, path)
    for h in STEP_CHOICES:
        if h * size <= STEP_BUDGET:
            return h
    return STEP_CHOICES[-1]


def arm_config(dynamics: Any, ranges: Sequence[tuple[float, float]], *,
               rule_base: str = "per-joint", labels: int = DEFAULT_LABELS,
               reference: ReferenceModel | None = None, noise: Noise | None = None,
               disturbance: bool | Disturbance = True, source: str = "reference",
               label_set: tuple[Labels, ...] | None = None,
               vartheta_factor: float = VARTHETA_FACTOR,
               ) -> tuple[RMFCConfig, ReferencePath, PathFacts]:
    """The RMFC configuration of an arm (module docstring, steps 1-3). `dynamics` is the
    model the defaults are computed from; `disturbance` may be a given Disturbance, and
    `label_set` given labels (then `labels` is ignored)."""
    n = dynamics.n
    check_rule_base(rule_base, n, labels)
    joint_types = dynamics.arm.joint_types
    ref = default_reference(ranges, joint_types) if reference is None else reference
    if len(ref.l1) != n:
        raise ArmSetupError(f"{source}: the reference model has {len(ref.l1)} joints, the arm "
                            f"{n}")
    path = reference_path(ref)
    check_reference(path, ranges, source)
    noise = Noise() if noise is None else noise
    if isinstance(disturbance, Disturbance):
        dist = disturbance
    else:
        dist = default_disturbance(path_facts(dynamics, path))
        dist = dist if disturbance else replace(dist, enabled=False)
    facts = path_facts(dynamics, path, dist)
    label_set = default_labels(path, labels) if label_set is None else label_set
    config = RMFCConfig(n=n, rule_base=rule_base, labels=label_set,
                        reference=ref, adaptation=Adaptation(), disturbance=dist, noise=noise)
    if not (math.isfinite(vartheta_factor) and vartheta_factor > 0):
        raise ArmSetupError(f"--vartheta-factor = {vartheta_factor!r}: must be > 0")
    config = replace(config, adaptation=default_adaptation(config, path, facts, noise,
                                                           vartheta_factor))
    return validate_config(config), path, facts


def paper_arm_config(rule_base: str = "per-joint", labels: int = DEFAULT_LABELS
                     ) -> RMFCConfig:
    """The paper's arm and scenario (reference model, eq. 32, noise box; the paper's five
    labels when K = 5, else K spread like them over +-1.8) with any rule base, and the open
    parameters by this module's recipe from the *nominal* model of Table I. The paper's own
    open parameters suit its grid only: with per-joint rules phi is about half as large,
    so vartheta0 = (8, 20) leaves the robust term too weak (joint 2 then diverges)."""
    paper = paper_config()
    nominal = derive.derive_dynamics(derive.paper_arm(nominal=True))
    label_set = paper.labels if labels == len(paper.labels[0].centres) else (
        (spread_labels(1.8, labels),) * 4)
    config, _, _ = arm_config(nominal, joint_ranges(("revolute",) * 2), rule_base=rule_base,
                              reference=paper.reference, noise=paper.noise,
                              disturbance=paper.disturbance, label_set=label_set)
    return config


def path_coupling(dynamics: Any, ranges: Sequence[tuple[float, float]],
                  centres: Sequence[float], step: float = COUPLING_STEP) -> float:
    """The largest correlation |G_ij| / sqrt(G_ii G_jj), i != j, of G = H^-1 of `dynamics`
    along the default reference swinging about `centres` (every `step` s over PATH_HORIZON)."""
    c = np.asarray(centres, dtype=float)
    shifted = [(lo - ci, hi - ci) for (lo, hi), ci in zip(ranges, c, strict=True)]
    path = reference_path(default_reference(shifted, dynamics.arm.joint_types), PATH_HORIZON,
                          step)
    worst = 0.0
    for q in path.qM:
        g = np.linalg.inv(np.asarray(dynamics.mass_matrix(q + c), dtype=float))
        d = np.sqrt(np.diag(g))
        corr = np.abs(g) / np.outer(d, d)
        np.fill_diagonal(corr, 0.0)
        worst = max(worst, float(corr.max()))
    return worst


def _edge_centres(lo: float, hi: float, peak: float) -> tuple[float, ...]:
    """The centres furthest from 0 on either side at which a swing reaching `peak` from its
    centre (transient included) keeps LIMIT_MARGIN of the distance to the nearer limit."""
    reach = peak / LIMIT_MARGIN
    return (lo + reach, hi - reach) if lo + reach < hi - reach else ()


def design_centres(dynamics: Any, ranges: Sequence[tuple[float, float]]
                   ) -> tuple[float, ...]:
    """Per joint, the point the default reference swings about: `reference_centres` (the
    middle of a range that keeps 0 too close to a limit), then, while the path's
    `path_coupling` exceeds COUPLING_LIMIT, the one move of a joint still centred at 0 to
    an edge centre (`_edge_centres`) that lowers it most (none when no move lowers it).
    Apply with `derive.arm.shift_joint_zeros`."""
    types = dynamics.arm.joint_types
    centres = list(reference_centres(ranges, types))
    # each joint's default swing about its centre (a range as wide, centred: nothing capped)
    wide = [(-(hi - lo) / 2, (hi - lo) / 2) for lo, hi in ranges]
    peaks = np.abs(reference_path(default_reference(wide, types)).qM).max(axis=0)
    worst = path_coupling(dynamics, ranges, centres)
    while worst > COUPLING_LIMIT:
        best = None
        for j, (lo, hi) in enumerate(ranges):
            if centres[j] != 0.0:
                continue
            for c in _edge_centres(lo, hi, float(peaks[j])):
                trial = [*centres[:j], c, *centres[j + 1:]]
                value = path_coupling(dynamics, ranges, trial)
                if best is None or value < best[0]:
                    best = (value, trial)
        if best is None or best[0] >= worst:
            break
        worst, centres = best
    return tuple(float(c) for c in centres)


def random_theta0_in_box(config: RMFCConfig, seed: int) -> np.ndarray:
    """theta0 without a model, for any arm: beta ~ U(-10, 10) as in the paper (clipped to
    +-beta_max), omega ~ U(omega_min, omega_max). The paper's omega ~ U(0, 2) fits only its
    own arm's inverse inertias (0.05-0.4): an arm with g_i ~ 20 would start with ghat 10x
    too small; a draw over the box (which the arm's g sets) is the scale-free reading."""
    n, N = config.n, initialise.rule_count(config)
    ad = config.adaptation
    rng = np.random.default_rng(int(seed))
    parts = []
    for i in range(n):
        parts.append(np.clip(rng.uniform(*initialise.BETA_RANGE, size=N), -ad.beta_max[i],
                             ad.beta_max[i]))
        parts.append(rng.uniform(ad.omega_min[i], ad.omega_max[i], size=N + 1))
    lo, hi = initialise.box_bounds(config)
    return np.clip(np.concatenate(parts), lo, hi)


def design_numbers(config: RMFCConfig, nominal: Any, horizon: float = PATH_HORIZON) -> dict:
    """The numbers behind the paper arm's open-parameter defaults (config.Adaptation
    docstring), from the nominal model along the reference trajectory (every PATH_STEP s
    over `horizon`) and the noise box:

    - noise_s: max |b^T P_i n| over n in the noise box (-> d0);
    - g_over_summu: max g0_i / min sum mu' (-> omega_max), mu' = [mu; 1];
    - z_over_phi: max |z_i| / phi, z = off-diagonal [H0^-1] tau0 + H0^-1 Delta, tau0 the
      nominal computed torque of the reference (-> vartheta0);
    - f_max: max |f0_i| (-> beta_max); g_max: max g0_i.
    """
    path = reference_path(config.reference, horizon)
    facts = path_facts(nominal, path, config.disturbance)
    sums, phis = firing_sums(config, np.concatenate([path.qM, path.qdM], axis=1))
    p = lyapunov_matrices(config)
    amp = max(abs(config.noise.low), abs(config.noise.high))
    return {
        "noise_s": _floats((np.abs(p[:, 1, 0]) + np.abs(p[:, 1, 1])) * amp),
        "g_over_summu": _floats(facts.g.max(axis=0) / (1.0 + sums).min(axis=0)),
        "z_over_phi": _floats((np.abs(facts.z) / phis).max(axis=0)),
        "f_max": _floats(np.abs(facts.f).max(axis=0)),
        "g_max": _floats(facts.g.max(axis=0)),
    }
