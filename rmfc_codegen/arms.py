"""The RMFC for an arbitrary arm: defaults that suit the arm, and the generate / simulate
pipeline behind `rmfc generate ARM` and `rmfc simulate ARM`.

The paper fixes its numbers for one two-link arm; for any other arm this module derives them
from the arm's joint ranges and its own model (the arm file is the only model there is, so it
plays the paper's *nominal* model: Remark 4 allows the controller's designer to use it):

1. Reference model per joint: qdd_M = l1 q_M + l2 qd_M + V sin(w t + phase), l1 = -w0^2,
   l2 = -2 zeta w0 (stable), V chosen so that the steady-state excursion of q_M is
   REFERENCE_FRACTION of the joint's half range (at most MAX_EXCURSION rad for a revolute
   joint, MAX_STROKE m for a prismatic one). A small TOML file overrides any field
   (`reference_overrides`).
2. Labels: K Gaussians per input, evenly spread over the range q_M (or qd_M) sweeps along
   the reference path plus LABEL_MARGIN, neighbours crossing at 1/2.
3. The open parameters (spec Section 4's recipe, computed along the reference path from the
   arm's model): omega box from g_i = [H^-1]_ii, vartheta0 from the uncertainty |z_i| / phi,
   d0 from the noise box, beta_max from f_i, and the disturbance of eq. 32's kind scaled to
   the arm's computed torque.
4. The integration step (`default_step`), theta0 (least squares on the arm's own model,
   or random: beta as in the paper, omega uniform over its box), and the run's outputs
   (reproduce.py's writers).

Everything is a small pure function over plain data (`ReferencePath`, `PathFacts`, the
config dataclasses).
"""

from __future__ import annotations

import json
import math
import time
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import numpy as np

from rmfc_codegen.config import (
    Adaptation,
    Disturbance,
    Labels,
    Noise,
    ReferenceModel,
    RMFCConfig,
    validate_config,
)

# --- the numbers this module chooses (README "Arbitrary arms") ------------------------------

DEFAULT_REVOLUTE_RANGE = (-math.pi, math.pi)  # rad, when the arm file gives no limits
DEFAULT_PRISMATIC_RANGE = (-0.25, 0.25)  # m
REFERENCE_FRACTION = 0.35  # steady-state excursion of q_M / half range of the joint
MAX_EXCURSION = 0.6  # rad: a revolute reference swings at most this far (paper: ~0.55)
MAX_STROKE = 0.1  # m: a prismatic reference swings at most this far
W0 = 2.0  # rad/s, natural frequency of the reference model (paper joint 2)
ZETA = 0.5  # damping ratio (paper: 0.5 on both joints)
# Frequencies and phases of v cycle like the paper's (0.8 pi, pi; sin, cos) so that
# neighbouring joints are not in step.
FREQUENCIES = (0.8 * math.pi, math.pi, 0.6 * math.pi)
PHASES = (0.0, 0.5 * math.pi)
DEFAULT_LABELS = 5  # K per input (paper)
LABEL_MARGIN = 1.3  # labels span 1.3x what the reference sweeps (transients, noise)
MIN_SPAN = (0.05, 0.1)  # rad (or m) and rad/s: the smallest half span of the labels
PATH_HORIZON = 20.0  # s of reference path the defaults look at (the paper's horizon)
PATH_STEP = 0.01  # s between path samples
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


class ArmSetupError(ValueError):
    """Bad input for an arbitrary-arm run: the message names the field and the bound."""


# --- joint ranges --------------------------------------------------------------------------


def joint_ranges(
    joint_types: Sequence[str], limits: Sequence[tuple[float, float] | None] | None = None
) -> tuple[tuple[float, float], ...]:
    """(lower, upper) per joint: the URDF limits where given, else the defaults
    (revolute +-pi, prismatic +-0.25 m)."""
    out = []
    for i, kind in enumerate(joint_types):
        given = limits[i] if limits is not None and i < len(limits) else None
        if given is not None:
            lo, hi = float(given[0]), float(given[1])
            if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
                raise ArmSetupError(f"joint {i + 1}: limits [{lo}, {hi}] must be finite, "
                                    "lower < upper")
            out.append((lo, hi))
        else:
            out.append(DEFAULT_PRISMATIC_RANGE if kind == "prismatic" else DEFAULT_REVOLUTE_RANGE)
    return tuple(out)


# --- reference model -----------------------------------------------------------------------


def steady_gain(l1: float, l2: float, w: float) -> float:
    """|q_M / v| of qdd = l1 q + l2 qd + v at frequency w (steady state)."""
    return 1.0 / math.hypot(-l1 - w * w, l2 * w)


def default_reference(
    ranges: Sequence[tuple[float, float]], joint_types: Sequence[str]
) -> ReferenceModel:
    """Per joint: a stable second-order model (w0 = 2 rad/s, zeta = 0.5) driven by a sine
    whose steady-state excursion of q_M is REFERENCE_FRACTION of the half range (at most
    MAX_EXCURSION rad, or MAX_STROKE m for a prismatic joint), about 0; start at rest at 0.

    v has no constant term (spec Section 2), so q_M swings about 0: a joint whose range does
    not contain 0 gets the largest excursion that fits, and `check_reference` says so."""
    n = len(ranges)
    l1, l2 = -W0 * W0, -2.0 * ZETA * W0
    amp, freq, phase = [], [], []
    for i, ((lo, hi), kind) in enumerate(zip(ranges, joint_types, strict=True)):
        w = FREQUENCIES[i % len(FREQUENCIES)]
        excursion = REFERENCE_FRACTION * (hi - lo) / 2
        if lo < 0 < hi:  # keep the swing about 0 inside the range
            excursion = min(excursion, 0.9 * -lo, 0.9 * hi)
        excursion = min(excursion, MAX_EXCURSION if kind == "revolute" else MAX_STROKE)
        amp.append(excursion / steady_gain(l1, l2, w))
        freq.append(w)
        phase.append(PHASES[i % len(PHASES)])
    return ReferenceModel(
        l1=(l1,) * n, l2=(l2,) * n, amplitude=tuple(amp), frequency=tuple(freq),
        phase=tuple(phase), q0=(0.0,) * n, qd0=(0.0,) * n,
    )


_REFERENCE_FIELDS = tuple(f.name for f in fields(ReferenceModel))


def reference_overrides(data: Mapping[str, Any], base: ReferenceModel, source: str
                        ) -> ReferenceModel:
    """`base` with the fields of a reference TOML mapping replaced. Each field is a list of
    n numbers, or one number for every joint. Raises ArmSetupError naming the field."""
    n = len(base.l1)
    changes: dict[str, tuple[float, ...]] = {}
    for key, value in data.items():
        if key not in _REFERENCE_FIELDS:
            raise ArmSetupError(f'{source}: unknown field "{key}" (allowed: '
                                f"{', '.join(_REFERENCE_FIELDS)})")
        values = [value] * n if _is_number(value) else value
        if not isinstance(values, list) or len(values) != n:
            raise ArmSetupError(f'{source}: field "{key}" must be a number or a list of '
                                f"n = {n} numbers (one per joint), got {value!r}")
        for k, v in enumerate(values):
            if not _is_number(v) or not math.isfinite(v):
                raise ArmSetupError(f'{source}: field "{key}"[{k}] must be a finite number, '
                                    f"got {v!r}")
        changes[key] = tuple(float(v) for v in values)
    ref = replace(base, **changes)
    for key in ("l1", "l2"):
        for k, v in enumerate(getattr(ref, key)):
            if not v < 0:
                raise ArmSetupError(f'{source}: field "{key}"[{k}] = {v!r} must be < 0 '
                                    "(the reference model must be stable)")
    for k, v in enumerate(ref.frequency):
        if v < 0:
            raise ArmSetupError(f'{source}: field "frequency"[{k}] = {v!r} must be >= 0')
    return ref


def _is_number(x: Any) -> bool:
    return isinstance(x, int | float) and not isinstance(x, bool)


def read_reference_file(path: str | Path, base: ReferenceModel) -> ReferenceModel:
    """A reference TOML file (top-level fields of `ReferenceModel`) applied to `base`."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            data = tomllib.load(f)
    except FileNotFoundError:
        raise ArmSetupError(f"{path}: file not found") from None
    except (OSError, tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ArmSetupError(f"{path}: not a readable TOML file: {exc}") from None
    data = data.get("reference", data) if isinstance(data.get("reference"), dict) else data
    return reference_overrides(data, base, str(path))


@dataclass(frozen=True)
class ReferencePath:
    """Samples of the reference trajectory: t (K), qM, qdM, qddM (K x n)."""

    t: np.ndarray
    qM: np.ndarray  # noqa: N815 - paper name
    qdM: np.ndarray  # noqa: N815
    qddM: np.ndarray  # noqa: N815


def reference_path(ref: ReferenceModel, horizon: float = PATH_HORIZON,
                   step: float = PATH_STEP) -> ReferencePath:
    """The reference model sampled every `step` s, integrated by classical RK4 at a tenth
    of it (the model is linear and smooth: 1 ms substeps are exact to ~1e-10 here)."""
    l1, l2 = np.asarray(ref.l1), np.asarray(ref.l2)
    amp, w, ph = np.asarray(ref.amplitude), np.asarray(ref.frequency), np.asarray(ref.phase)

    def accel(t: float, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
        return l1 * q + l2 * qd + amp * np.sin(w * t + ph)

    count = int(round(horizon / step)) + 1
    q, qd = np.asarray(ref.q0, float).copy(), np.asarray(ref.qd0, float).copy()
    h, sub = step / 10, 10
    qs, qds, qdds = [], [], []
    for k in range(count):
        t = k * step
        qs.append(q.copy())
        qds.append(qd.copy())
        qdds.append(accel(t, q, qd))
        for m in range(sub):
            tt = t + m * h
            k1q, k1v = qd, accel(tt, q, qd)
            k2q, k2v = qd + h / 2 * k1v, accel(tt + h / 2, q + h / 2 * k1q, qd + h / 2 * k1v)
            k3q, k3v = qd + h / 2 * k2v, accel(tt + h / 2, q + h / 2 * k2q, qd + h / 2 * k2v)
            k4q, k4v = qd + h * k3v, accel(tt + h, q + h * k3q, qd + h * k3v)
            q = q + h / 6 * (k1q + 2 * k2q + 2 * k3q + k4q)
            qd = qd + h / 6 * (k1v + 2 * k2v + 2 * k3v + k4v)
    return ReferencePath(np.arange(count) * step, np.array(qs), np.array(qds), np.array(qdds))


def check_reference(path: ReferencePath, ranges: Sequence[tuple[float, float]],
                    source: str = "reference") -> None:
    """The reference must stay inside the joint ranges: ArmSetupError naming the joint."""
    for i, (lo, hi) in enumerate(ranges):
        low, high = float(path.qM[:, i].min()), float(path.qM[:, i].max())
        if low < lo or high > hi:
            raise ArmSetupError(
                f"{source}: joint {i + 1}'s reference q_M sweeps [{low:.4g}, {high:.4g}], "
                f"outside its range [{lo:.4g}, {hi:.4g}]: lower reference.amplitude[{i}] "
                "or change q0 (q_M swings about 0)")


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
    """(sum_j mu_j, phi) per joint at each state of xs (K x 2n): arrays K x n."""
    from rmfc_codegen.reference_numpy import kron_all, memberships

    n = config.n
    sums, phis = np.empty((len(xs), n)), np.empty((len(xs), n))
    for k, x in enumerate(xs):
        per_input = [memberships(np.asarray(lab.centres), np.asarray(lab.widths), x[j])
                     for j, lab in enumerate(config.labels)]
        for i in range(n):
            read = per_input if config.rule_base == "grid" else [per_input[i], per_input[n + i]]
            mu = kron_all(read)
            sums[k, i] = mu.sum()
            phis[k, i] = np.sqrt(np.clip(mu * (1 - mu), 0, None)).sum()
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
    """`PathFacts` of a derive Dynamics along `path` (disturbance of eq. 32 if given)."""
    gs, fs, taus, zs = [], [], [], []
    for t, q, qd, qdd in zip(path.t, path.qM, path.qdM, path.qddM, strict=True):
        H = np.asarray(dynamics.mass_matrix(q), float)
        bias = np.asarray(dynamics.coriolis(q, qd), float) + np.asarray(dynamics.gravity(q))
        Hinv = np.linalg.inv(H)  # n <= 6: the whole inverse is needed (its diagonal is g)
        tau = H @ qdd + bias
        delta = np.zeros(len(q))
        if dist is not None and dist.enabled:
            delta = np.asarray(dist.velocity_gain) @ np.sin(qd) + np.asarray(
                dist.time_amplitude) * math.sin(dist.time_frequency * t)
        off = Hinv - np.diag(np.diag(Hinv))
        gs.append(np.diag(Hinv))
        fs.append(-Hinv @ bias)
        taus.append(tau)
        zs.append(off @ tau + Hinv @ delta)
    return PathFacts(np.array(gs), np.array(fs), np.array(taus), np.array(zs))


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
    from rmfc_codegen.build import lyapunov_matrices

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


# --- the whole configuration ---------------------------------------------------------------


@dataclass(frozen=True)
class ArmSetup:
    """Everything a run of an arbitrary arm needs: the arm and its model, the configuration,
    the joint ranges, the reference path the defaults came from, the step and the timings."""

    name: str
    arm: Any  # derive.Arm
    dynamics: Any  # derive.Dynamics
    config: RMFCConfig
    ranges: tuple[tuple[float, float], ...]
    path: ReferencePath = field(repr=False)
    facts: PathFacts = field(repr=False)
    step: float
    derive_seconds: float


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
    import derive
    from rmfc_codegen.config import paper_config

    paper = paper_config()
    nominal = derive.derive_dynamics(derive.paper_arm(nominal=True))
    label_set = paper.labels if labels == len(paper.labels[0].centres) else (
        (spread_labels(1.8, labels),) * 4)
    config, _, _ = arm_config(nominal, joint_ranges(("revolute",) * 2), rule_base=rule_base,
                              reference=paper.reference, noise=paper.noise,
                              disturbance=paper.disturbance, label_set=label_set)
    return config


def load_arm_file(path: str | Path) -> tuple[Any, tuple[tuple[float, float] | None, ...] | None]:
    """(Arm, joint limits or None) of a .toml or .urdf arm file (derive errors pass through)."""
    import derive
    from derive.urdf import read_urdf

    path = Path(path)
    if path.suffix.lower() == ".urdf":
        imp = read_urdf(path)
        return imp.arm, imp.limits
    arm = derive.load_arm(path)
    limits = tuple(getattr(link, "range", None) for link in arm.links)
    return arm, (limits if any(v is not None for v in limits) else None)


def setup_arm(arm_file: str | Path, *, rule_base: str = "per-joint",
              labels: int = DEFAULT_LABELS, reference_file: str | Path | None = None,
              noise: bool = False, disturbance: bool = True, seed: int = 0,
              step: float | None = None, vartheta_factor: float = VARTHETA_FACTOR) -> ArmSetup:
    """Load, derive and configure an arm file (the first half of `rmfc generate/simulate`)."""
    arm, limits = load_arm_file(arm_file)
    return setup_for(arm, limits, rule_base=rule_base, labels=labels,
                     reference_file=reference_file, noise=noise, disturbance=disturbance,
                     seed=seed, step=step, name=arm.name or Path(arm_file).stem,
                     vartheta_factor=vartheta_factor)


def setup_for(arm: Any, limits: Sequence[tuple[float, float] | None] | None = None, *,
              rule_base: str = "per-joint", labels: int = DEFAULT_LABELS,
              reference_file: str | Path | None = None, noise: bool = False,
              disturbance: bool = True, seed: int = 0, step: float | None = None,
              dynamics: Any = None, name: str | None = None,
              vartheta_factor: float = VARTHETA_FACTOR) -> ArmSetup:
    """`setup_arm` for a derive Arm (and its joint limits); `dynamics` skips the derivation."""
    import derive

    check_rule_base(rule_base, arm.n, labels)
    start = time.perf_counter()
    dyn = derive.derive_dynamics(arm) if dynamics is None else dynamics
    derive_seconds = time.perf_counter() - start
    ranges = joint_ranges(arm.joint_types, limits)
    reference = None
    source = "reference"
    if reference_file is not None:
        reference = read_reference_file(reference_file, default_reference(ranges,
                                                                          arm.joint_types))
        source = str(reference_file)
    nz = replace(Noise(), enabled=noise, seed=seed)
    config, path, facts = arm_config(dyn, ranges, rule_base=rule_base, labels=labels,
                                     reference=reference, noise=nz, disturbance=disturbance,
                                     source=source, vartheta_factor=vartheta_factor)
    chosen = default_step(config, path) if step is None else step
    return ArmSetup(name or arm.name or "arm", arm, dyn, config, ranges, path, facts, chosen,
                    derive_seconds)


# --- generate: build, generate C, compile --------------------------------------------------


@dataclass(frozen=True)
class Generated:
    """What `generate_arm` made: the closed loop, the compiled model and the report."""

    closed_loop: Any  # build.ClosedLoop
    compiled: Any  # compile.CompiledModel
    report: dict


def generate_arm(setup: ArmSetup, out: str | Path | None = None,
                 cache: str | Path | None = None) -> Generated:
    """Build the closed loop of `setup`, generate its C and compile it (the disk cache of
    `compile` is reused; `cache` points it elsewhere, e.g. a fresh directory to time gcc).
    With `out`, writes `<name>.c`, `<name>_cdef.h` and `generate.json` there."""
    from rmfc_codegen import build, generate
    from rmfc_codegen import compile as cmp

    t0 = time.perf_counter()
    cl = build.build_closed_loop(setup.config, setup.dynamics)
    t1 = time.perf_counter()
    model = generate.generate(cl)
    t2 = time.perf_counter()
    flags = cmp.simulation_flags()
    root = Path(cache) if cache is not None else cmp.cache_root()
    cached = (root / cmp.cache_key(model.source, model.cdef, flags)).is_dir()
    compiled = cmp.load(model, flags, cache=Path(cache) if cache is not None else None)
    t3 = time.perf_counter()
    c = setup.config
    report = {
        "arm": setup.name, "n": c.n, "joints": list(setup.arm.joint_types),
        "rule_base": c.rule_base, "labels": [lab.count for lab in c.labels],
        "rules_per_joint": cl.controller.rules, "adaptive_parameters": cl.n_p + c.n,
        "states": cl.n_x, "c_lines": model.source.count("\n"), "c_bytes": len(model.source),
        "library_bytes": Path(compiled.library).stat().st_size,
        "rhs_instructions": int(cl.rhs.n_instructions()),
        "derive_seconds": round(setup.derive_seconds, 3),
        "derive_sympy_seconds": round(setup.dynamics.stats.derive_seconds, 3),
        "derive_cache_hit": setup.dynamics.stats.cache_hit,
        "build_seconds": round(t1 - t0, 3), "generate_seconds": round(t2 - t1, 3),
        "compile_seconds": round(t3 - t2, 3), "compile_cache_hit": cached,
        "library": str(compiled.library), "step": setup.step,
    }
    if out is not None:
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        stem = _c_name(setup.name)
        (out / f"{stem}.c").write_text(model.source)
        (out / f"{stem}_cdef.h").write_text(model.cdef)
        report["files"] = [str(out / f"{stem}.c"), str(out / f"{stem}_cdef.h"),
                           str(out / "generate.json")]
        (out / "generate.json").write_text(json.dumps({"report": report,
                                                       "config": repr(setup.config)},
                                                      indent=2) + "\n")
    _register_compiled(cl, compiled, flags)
    return Generated(cl, compiled, report)


def _c_name(name: str) -> str:
    text = "".join(ch if ch.isalnum() or ch == "_" else "_" for ch in name)
    return text if text and not text[0].isdigit() else f"arm_{text}"


def _register_compiled(closed_loop: Any, compiled: Any, flags: tuple[str, ...]) -> None:
    """Hand the compiled model to the compiled simulation backends, so that simulating this
    closed loop does not generate its C a second time (backends keep one per closed loop)."""
    from rmfc_codegen import backends

    per_loop = getattr(backends, "_COMPILED", None)
    if per_loop is not None:
        per_loop.setdefault(closed_loop, {})[flags] = compiled


def format_generate_report(report: Mapping[str, Any]) -> str:
    """The lines `rmfc generate` prints."""
    labels = report["labels"]
    k = labels[0] if len(set(labels)) == 1 else labels
    lines = [
        f"arm {report['arm']}: n = {report['n']} ({', '.join(report['joints'])})",
        f"rule base {report['rule_base']}, K = {k} labels per input: "
        f"N = {report['rules_per_joint']:,} rules per joint, "
        f"{report['adaptive_parameters']:,} adaptive parameters, "
        f"{report['states']:,} closed-loop states",
        f"C: {report['c_lines']:,} lines, {report['c_bytes'] / 1024:.1f} kB; library "
        f"{report['library_bytes'] / 1024:.1f} kB; rhs {report['rhs_instructions']:,} "
        "VM instructions",
        f"times: derive {report['derive_seconds']:.2f} s"
        + (" (cached)" if report["derive_cache_hit"] else "")
        + f", build {report['build_seconds']:.2f} s, generate {report['generate_seconds']:.2f} s,"
        f" compile {report['compile_seconds']:.2f} s"
        + (" (cached)" if report["compile_cache_hit"] else ""),
        f"library: {report['library']}",
    ]
    lines += [f"wrote {f}" for f in report.get("files", [])]
    return "\n".join(lines)


# --- simulate ------------------------------------------------------------------------------

THETA0_KINDS = ("nominal", "random")


def random_theta0(config: RMFCConfig, seed: int) -> np.ndarray:
    """theta0 without a model, for any arm: beta ~ U(-10, 10) as in the paper (clipped to
    +-beta_max), omega ~ U(omega_min, omega_max). The paper's omega ~ U(0, 2) fits only its
    own arm's inverse inertias (0.05-0.4): an arm with g_i ~ 20 would start with ghat 10x
    too small; a draw over the box (which the arm's g sets) is the scale-free reading."""
    from rmfc_codegen.initialise import BETA_RANGE, box_bounds, rule_count

    n, N = config.n, rule_count(config)
    ad = config.adaptation
    rng = np.random.default_rng(int(seed))
    parts = []
    for i in range(n):
        parts.append(np.clip(rng.uniform(*BETA_RANGE, size=N), -ad.beta_max[i], ad.beta_max[i]))
        parts.append(rng.uniform(ad.omega_min[i], ad.omega_max[i], size=N + 1))
    lo, hi = box_bounds(config)
    return np.clip(np.concatenate(parts), lo, hi)


def initial_theta(setup: ArmSetup, kind: str, seed: int) -> tuple[np.ndarray, Any]:
    """(theta0, FitReport or None): "nominal" = least squares on the arm's own model (paper
    Remark 4, with the arm file as the nominal model), "random" = the paper's draw."""
    from rmfc_codegen import initialise

    if kind == "random":
        return random_theta0(setup.config, seed), None
    if kind == "nominal":
        return initialise.nominal_theta0(setup.config, setup.dynamics, seed=seed)
    raise ArmSetupError(f"--theta0 = {kind!r}: must be one of {', '.join(THETA0_KINDS)}")


def simulate_arm(setup: ArmSetup, *, horizon: float = PATH_HORIZON, backend: str | None = None,
                 theta0: str = "nominal", seed: int = 0, offset: float = 0.0,
                 generated: Generated | None = None, progress: bool = False) -> Any:
    """Run the closed loop; returns a reproduce.ScenarioResult (scenario named like the
    paper's, "<theta0>-<clean|noise>"). `offset` starts the plant at q_M(0) + offset (rad or
    m on every joint) to show convergence from an initial error."""
    from rmfc_codegen import build, reproduce, simulate

    backend = reproduce.default_backend() if backend is None else backend
    if backend not in simulate.BACKENDS:
        raise ArmSetupError(f"--backend = {backend!r}: must be one of "
                            f"{', '.join(sorted(simulate.BACKENDS))}")
    if not (isinstance(horizon, int | float) and math.isfinite(horizon) and horizon > 0):
        raise ArmSetupError(f"--horizon = {horizon!r}: must be a positive number of seconds")
    config = setup.config
    reproduce.check_step(config, horizon, setup.step)
    start = time.perf_counter()
    th0, fit = initial_theta(setup, theta0, seed)
    if generated is None and backend != "vm":
        generated = generate_arm(setup)
    cl = generated.closed_loop if generated is not None else build.build_closed_loop(
        config, setup.dynamics)
    q0 = np.asarray(config.reference.q0) + offset
    x0 = build.initial_state(cl, th0, q0=q0)
    every = max(1, int(round(reproduce.OUTPUT_PERIOD / setup.step)))
    steps = int(round(horizon / setup.step))
    every = every if steps % every == 0 else 1
    traj = simulate.simulate(cl, x0, horizon, setup.step, theta0=th0,
                             noise_samples=reproduce.noise_samples(config, horizon),
                             backend=backend, output_every=every, progress=progress)
    seconds = time.perf_counter() - start
    scenario = f"{theta0}-{'noise' if config.noise.enabled else 'clean'}"
    summary = reproduce.summarise(scenario, traj, config)
    summary["finite"] = bool(all(np.all(np.isfinite(getattr(traj, k)))
                                 for k in ("q", "qd", "tau", "ghat", "vartheta")))
    return reproduce.ScenarioResult(scenario, traj, th0, summary, fit, seconds)


def convergence(traj: Any) -> tuple[np.ndarray, np.ndarray]:
    """(RMS of q - q_M over the first tenth, over the last half), per joint."""
    t, err = np.asarray(traj.t), np.asarray(traj.q) - np.asarray(traj.qM)
    horizon = t[-1] - t[0]
    first = t <= t[0] + 0.1 * horizon
    last = t >= t[0] + 0.5 * horizon
    rms = lambda m: np.sqrt(np.mean(err[m] ** 2, axis=0))  # noqa: E731
    return rms(first), rms(last)


def write_run(out: str | Path, setup: ArmSetup, result: Any, meta: Mapping[str, Any]
              ) -> list[Path]:
    """reproduce.py's outputs (results.npz, summary.json, run.json, figures) plus
    `joints.png` (q and q_M of every joint) and `config.txt`; returns the figure paths."""
    from rmfc_codegen import reproduce

    out = Path(out)
    reproduce.write_outputs(out, [result], dict(meta))
    (out / "config.txt").write_text(repr(setup.config) + "\n")
    figures = sorted(out.glob("fig*.png"))
    figures.append(joint_figure(out / "joints.png", result.trajectory, setup.name))
    return figures


def joint_figure(path: Path, traj: Any, title: str) -> Path:
    """q_i and q_M,i over time, one panel per joint, error on a twin axis."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = traj.q.shape[1]
    cols = 2 if n > 3 else 1
    rows = math.ceil(n / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(7 * cols, 2.2 * rows + 0.6), sharex=True,
                             squeeze=False)
    for i in range(rows * cols):
        ax = axes[i % rows, i // rows]
        if i >= n:
            ax.set_visible(False)
            continue
        ax.plot(traj.t, traj.qM[:, i], "k--", lw=1.0, label="$q_M$")
        ax.plot(traj.t, traj.q[:, i], lw=1.0, label="$q$")
        err = ax.twinx()
        err.plot(traj.t, traj.q[:, i] - traj.qM[:, i], "r", lw=0.6, alpha=0.7)
        err.set_ylabel("$q - q_M$", color="r")
        err.tick_params(axis="y", colors="r")
        ax.set_ylabel(f"joint {i + 1}")
        ax.grid(alpha=0.3)
        if i == 0:
            ax.legend(loc="upper left", fontsize=8)
    for ax in axes[-1]:
        ax.set_xlabel("t (s)")
    fig.suptitle(f"{title}: joint positions and reference")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def format_summary(summary: Mapping[str, Any], first: np.ndarray, last: np.ndarray) -> str:
    """The lines `rmfc simulate` prints: RMS per window and joint, max |tau|, the box."""
    n = len(first)
    lines = [f"{'joint':>5} {'rms 0-2 s':>11} {'rms 2-10 s':>11} {'rms 10-20 s':>12} "
             f"{'rms 1st 10%':>12} {'rms last 50%':>13} {'max|tau|':>10} {'min ghat':>10}"]
    for i in range(n):
        cells = []
        for w in ("0-2", "2-10", "10-20"):
            v = summary["rms"].get(w)
            cells.append("-" if v is None else f"{v[i]:.4g}")
        lines.append(f"{i + 1:>5} {cells[0]:>11} {cells[1]:>11} {cells[2]:>12} "
                     f"{first[i]:>12.4g} {last[i]:>13.4g} {summary['max_tau'][i]:>10.4g} "
                     f"{summary['min_ghat'][i]:>10.4g}")
    lines.append("parameters within eps_theta of their box: "
                 + ("yes" if summary["theta_in_box"] else "NO")
                 + "; all values finite: " + ("yes" if summary.get("finite", True) else "NO"))
    return "\n".join(lines)


# --- rmfc generate / rmfc simulate ---------------------------------------------------------


def resolve_arm(spec: str) -> Path:
    """A path (.toml or .urdf), or the name of a shipped arm (``planar_3link``, ...)."""
    from derive import arm_path

    return arm_path(spec)


def _common_arguments(p: Any) -> None:
    p.add_argument("arm", metavar="ARM",
                   help="arm file (.toml or .urdf) or the name of a shipped arm")
    p.add_argument("--rule-base", choices=("grid", "per-joint"), default="per-joint",
                   help="grid: the paper's K^(2n) rules (n <= 3); per-joint: joint i's rules "
                        "read (q_i, qd_i), K^2 rules (default)")
    p.add_argument("--labels", type=int, default=DEFAULT_LABELS, metavar="K",
                   help=f"membership functions per input (default {DEFAULT_LABELS})")
    p.add_argument("--reference", metavar="FILE",
                   help="TOML file overriding the reference model (fields l1, l2, amplitude, "
                        "frequency, phase, q0, qd0: a list per joint or one number)")
    p.add_argument("--noise", action="store_true",
                   help="measurement noise on (uniform in [-0.056, 0.05], paper)")
    p.add_argument("--no-disturbance", action="store_true",
                   help="no disturbance (default: eq. 32's kind, scaled to the arm)")
    p.add_argument("--step", type=float, default=None,
                   help="RK4 step in s (default: chosen from the robust term's size)")
    p.add_argument("--seed", type=int, default=0, help="theta0 and noise seed (default 0)")
    p.add_argument("--vartheta-factor", type=float, default=VARTHETA_FACTOR, metavar="F",
                   help=f"vartheta0 = F max |z_i| / phi (default {VARTHETA_FACTOR}, spec "
                        "Sec. 4; about 4 under measurement noise)")


def _setup_from(args: Any) -> ArmSetup:
    return setup_arm(resolve_arm(args.arm), rule_base=args.rule_base, labels=args.labels,
                     reference_file=args.reference, noise=args.noise,
                     disturbance=not args.no_disturbance, seed=args.seed, step=args.step,
                     vartheta_factor=args.vartheta_factor)


def add_commands(sub: Any, user_error: type[Exception]) -> None:
    """Register `rmfc generate` and `rmfc simulate` on the subparsers of the CLI."""
    gen = sub.add_parser(
        "generate", help="derive, build, generate and compile the RMFC of any arm",
        description="Derive the arm's dynamics, configure the RMFC for it (reference model, "
                    "labels and open parameters from its joint ranges and model), build the "
                    "closed loop, generate its C and compile it; print what was made.")
    _common_arguments(gen)
    gen.add_argument("--out", metavar="DIR", help="write the generated C and generate.json")

    sim = sub.add_parser(
        "simulate", help="run the closed loop of any arm (outputs as `rmfc paper`)",
        description="Run the RMFC closed loop of an arm; write results.npz, summary.json, "
                    "run.json, the figures of `rmfc paper` and joints.png into --out.")
    _common_arguments(sim)
    sim.add_argument("--out", metavar="DIR", default=None,
                     help="output directory (default rmfc-simulate-<arm>)")
    sim.add_argument("--horizon", type=float, default=PATH_HORIZON, help="seconds (default 20)")
    sim.add_argument("--theta0", choices=THETA0_KINDS, default="nominal",
                     help="nominal: least squares on the arm's own model (default); random: "
                          "beta ~ U(-10, 10), omega uniform over its box")
    sim.add_argument("--offset", type=float, default=0.0,
                     help="start the plant at q_M(0) + OFFSET on every joint (default 0)")
    sim.add_argument("--backend", default=None,
                     help="vm, integrator or driver (default: the fastest available)")
    sim.add_argument("--quiet", action="store_true", help="no progress bar")

    def generate_command(args: Any) -> int:
        try:
            setup = _setup_from(args)
            made = generate_arm(setup, args.out)
        except ArmSetupError as exc:
            raise user_error(str(exc)) from exc
        print(format_generate_report(made.report))
        return 0

    def simulate_command(args: Any) -> int:
        from rmfc_codegen.reproduce import ReproduceError

        try:
            setup = _setup_from(args)
            out = Path(args.out or f"rmfc-simulate-{_c_name(setup.name)}")
            start = time.perf_counter()
            result = simulate_arm(setup, horizon=args.horizon, backend=args.backend,
                                  theta0=args.theta0, seed=args.seed, offset=args.offset,
                                  progress=not args.quiet)
        except (ArmSetupError, ReproduceError) as exc:
            raise user_error(str(exc)) from exc
        meta = {"arm": setup.name, "arm_file": str(resolve_arm(args.arm)),
                "horizon": args.horizon, "step": setup.step, "seed": args.seed,
                "theta0": args.theta0, "offset": args.offset,
                "backend": args.backend or "default", "rule_base": setup.config.rule_base,
                "rules_per_joint": rules_per_joint(setup.config.rule_base, setup.config.n,
                                                   args.labels),
                "seconds": round(time.perf_counter() - start, 3),
                "ranges": setup.ranges, "config": repr(setup.config)}
        figures = write_run(out, setup, result, meta)
        first, last = convergence(result.trajectory)
        print(f"arm {setup.name}: n = {setup.config.n}, rule base {setup.config.rule_base}, "
              f"step {setup.step:g} s, {args.horizon:g} s in {result.seconds:.1f} s")
        print(format_summary(result.summary, first, last))
        print(f"written to {out.resolve()} ({', '.join(f.name for f in figures)})")
        return 0 if result.summary["finite"] else 1

    gen.set_defaults(func=generate_command)
    sim.set_defaults(func=simulate_command)
