"""Every number of the RMFC in one place: the paper's values and this project's open choices.

The paper (Tsai, Wang, Lin, Section V) fixes the reference model, the membership functions,
the gains Q, R, sigma1, sigma2 and eps; `../shared/rmfc-spec.md` fixes how to read them. The
paper leaves the dead zone d0, the parameter box, eps_theta, r_vartheta and vartheta0 open;
their defaults here are the project's choice for the paper's two-link arm (see README,
"Open parameters"). Everything is a plain frozen dataclass of tuples, so a configuration
hashes, compares and prints as data, and no stage keeps a hidden default of its own.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

# ConfigError (raised by validate_config) lives with the library's other errors; importable
# from here as before.
from rmfc_codegen.errors import ConfigError

RULE_BASES = ("grid", "per-joint")

# Leakage of vartheta toward vartheta0 that acts inside the dead zone too (1/s for
# r_vartheta = 1; `laws.vartheta_rate_raw`). Not in the paper: 0 keeps the paper's law.
# docs/discrete-rmfc.md "Long runs" measures what it buys over 1 000 s of noise.
VARTHETA_LEAK = 0.0


@dataclass(frozen=True)
class Labels:
    """Gaussian membership functions of one input, `exp(-(x - m)^2 / a)` (paper eq. 4).

    Paper default: five labels NB NS ZE PS PB at m = -1.8, -0.8, 0, 0.8, 1.8 with a = 1/4.
    """

    centres: tuple[float, ...] = (-1.8, -0.8, 0.0, 0.8, 1.8)
    widths: tuple[float, ...] = (0.25, 0.25, 0.25, 0.25, 0.25)

    @property
    def count(self) -> int:
        return len(self.centres)


@dataclass(frozen=True)
class ReferenceModel:
    """`qdd_M = L1 q_M + L2 qd_M + v(t)`, `v_i = amplitude_i sin(frequency_i t + phase_i)`
    (paper eq. 3 and Section V; spec Section 2).

    Paper: L1 = diag(-1, -4), L2 = diag(-1, -2), v1 = pi sin(0.8 pi t),
    v2 = 1.5 pi cos(pi t) (phase pi/2), q(0) = q_M(0) = (-1.5, -1.2), rates 0.
    """

    l1: tuple[float, ...] = (-1.0, -4.0)
    l2: tuple[float, ...] = (-1.0, -2.0)
    amplitude: tuple[float, ...] = (math.pi, 1.5 * math.pi)
    frequency: tuple[float, ...] = (0.8 * math.pi, math.pi)
    phase: tuple[float, ...] = (0.0, 0.5 * math.pi)
    q0: tuple[float, ...] = (-1.5, -1.2)
    qd0: tuple[float, ...] = (0.0, 0.0)


@dataclass(frozen=True)
class Disturbance:
    """`Delta_i = sum_j velocity_gain[i][j] sin(qd_j) + time_amplitude_i sin(time_frequency t)`
    (paper eq. 32; spec Section 5).

    Paper: Delta_1 = 2.0 sin(qd1) + 2.5 sin(qd2) + 0.5 sin(t),
           Delta_2 = 5.0 sin(qd1) + 4.0 sin(qd2) + 0.4 sin(t).
    """

    velocity_gain: tuple[tuple[float, ...], ...] = ((2.0, 2.5), (5.0, 4.0))
    time_amplitude: tuple[float, ...] = (0.5, 0.4)
    time_frequency: float = 1.0
    enabled: bool = True


@dataclass(frozen=True)
class Noise:
    """Measurement noise `qbar = q + n_p`, `qdbar = qd + n_v` (spec Section 1 and 5).

    Independent, white, uniform in [low, high] (the paper prints [-0.056, 0.05]); each sample
    is held for `period` seconds. `seed` makes a run repeatable to the byte.

    period (open; project's choice) = 1 ms: "white" noise has to be held over some interval
    in a simulation; 1 ms is a usual sensor/controller sample time, is far faster than the
    arm (reference bandwidth ~3 rad/s) and is independent of the integration step, so a
    step-convergence check halves the step on the SAME noise realisation (the step must
    divide the period: 1/4, 1/8, 1/16 ms ...).
    """

    low: float = -0.056
    high: float = 0.05
    period: float = 1e-3
    enabled: bool = False
    seed: int = 0


@dataclass(frozen=True)
class Adaptation:
    """Gains and bounds of the adaptation law (paper eqs. 24-28; spec Section 4).

    Paper values: Q_i = 10 I, sigma1 = 0.002, sigma2 = 0.001, eps = 0.005,
    R_1 = diag(0.01 I_N, 32000 I_(N+1)), R_2 = diag(0.025 I_N, 20000 I_(N+1)).
    Open (project's choice, README "Open parameters"): d0, the box
    (beta_max, omega_min, omega_max, vartheta_max), eps_theta, r_vartheta, vartheta0.
    Per-joint tuples have one entry per joint. The defaults are for the paper's arm and
    scenarios; each follows from a number of the nominal model or the noise, measured by
    `rmfc_codegen.design.design_numbers()` (docs/open-parameters.md has the runs):

    - d0 = (0.84, 0.245): max |b^T P_i n| over the noise box, (|p21| + |p22|) * 0.056 with
      b^T P_1 = (5, 10), b^T P_2 = (1.25, 3.125). Inside it s_i may be noise alone, so no
      adaptation. Measured without it (d0 = 0, 20 s, noise): omega drifts down (min ghat_1
      0.070 vs 0.121) and torque peaks double, though the arm still tracks; 1.2x that,
      (1.0, 0.3), tracked slightly worse.
    - omega_min = 0.01 > eps_theta, so ghat_i >= (omega_min - eps_theta) > 0 always.
    - omega_max = (0.06, 0.25): max g0_i / min sum mu' along the reference path of the
      nominal model, (0.052, 0.242), rounded up to two decimals: the smallest box in which
      omega at its bound still gives ghat_i >= max g_i on the whole path, so ghat never
      starts below g. It is the main lever: R_omega (32000, 20000) moves omega only ~1e-3 per
      s, so ghat stays near its start, and omega0 ~ U(0, 2) clipped into this box (mostly at
      the bound) is a rough bound on [H^-1]_ii built in. (0.1, 0.4) (2x, 1.65x) tracked for
      seed 0 but not for seeds 1-3 (joint 2, 10-20 s RMS 0.11-0.17 rad: ghat_2 2-4x g_2).
    - eps_theta = 0.005: projection layer, thin against omega_min (ghat stays positive) and
      against beta_max and vartheta_max (parameters stay essentially in the box).
    - beta_max = 100: 7x the largest |f0_i| (13.9 rad/s^2) along the path; only a guard.
    - vartheta0 = (8, 20): 1.35 x max |z_i| / phi of the nominal model along the path
      ((5.83, 14.75) -> (7.9, 19.9), rounded up); z_i = coupling [H^-1]_ij tau_j + [H^-1
      Delta]_i. The real arm's |z| / phi is 1.2x the nominal's, so 1.35 covers vartheta* of
      Assumption 1 with margin. Measured: 1.0x, (6, 15), fails the 0.1 rad residual on joint
      2; 2x, (12, 30), tracks tighter but the nominal model's head start nearly vanishes and
      torque peaks grow; larger is also stiffer (the tanh layer's pole grows with vartheta).
    - vartheta_max = 4 vartheta0 = (32, 80): room to adapt (paper runs end at <= (14, 24)).
    - r_vartheta = (1, 1): vartheta moves at phi varphi s ~ a few per second outside the dead
      zone: it settles within the first 2-10 s of the run.
    - vartheta_leak = 0 (`VARTHETA_LEAK`, not the paper's): a leakage - vartheta_leak
      (vartheta_i - vartheta0_i) / r_vartheta_i of eq. 26 that also acts inside the dead
      zone, against vartheta's ratchet under measurement noise over long runs.
    """

    q_weight: tuple[float, ...] = (10.0, 10.0)
    sigma1: float = 0.002
    sigma2: float = 0.001
    eps: float = 0.005
    r_beta: tuple[float, ...] = (0.01, 0.025)
    r_omega: tuple[float, ...] = (32000.0, 20000.0)
    r_vartheta: tuple[float, ...] = (1.0, 1.0)
    d0: tuple[float, ...] = (0.84, 0.245)
    eps_theta: float = 0.005
    beta_max: tuple[float, ...] = (100.0, 100.0)
    omega_min: tuple[float, ...] = (0.01, 0.01)
    omega_max: tuple[float, ...] = (0.06, 0.25)
    vartheta0: tuple[float, ...] = (8.0, 20.0)
    vartheta_max: tuple[float, ...] = (32.0, 80.0)
    vartheta_leak: float = VARTHETA_LEAK


@dataclass(frozen=True)
class RMFCConfig:
    """The whole controller and scenario: n joints, rule base, labels, reference, gains.

    `labels` holds one `Labels` per controller input, ordered [qbar_1..qbar_n,
    qdbar_1..qdbar_n]; `rule_base` is "grid" (the paper's full grid over all 2n inputs,
    N = K^(2n)) or "per-joint" (joint i's rules read only (qbar_i, qdbar_i), N = K^2).
    """

    n: int = 2
    rule_base: str = "grid"
    labels: tuple[Labels, ...] = field(default_factory=lambda: (Labels(),) * 4)
    reference: ReferenceModel = field(default_factory=ReferenceModel)
    adaptation: Adaptation = field(default_factory=Adaptation)
    disturbance: Disturbance = field(default_factory=Disturbance)
    noise: Noise = field(default_factory=Noise)


def paper_config(**changes: object) -> RMFCConfig:
    """The paper's two-link configuration (Section V), with keyword overrides."""
    return replace(RMFCConfig(), **changes)


def _finite(name: str, value: float) -> None:
    if not math.isfinite(value):
        raise ConfigError(f"{name} = {value!r}: must be a finite number")


def _length(name: str, values: tuple, n: int) -> None:
    if len(values) != n:
        raise ConfigError(f"{name} has {len(values)} entries: needs n = {n} (one per joint)")
    for k, v in enumerate(values):
        _finite(f"{name}[{k}]", v)


def _each(name: str, values: tuple, test, bound: str) -> None:
    for k, v in enumerate(values):
        if not test(v):
            raise ConfigError(f"{name}[{k}] = {v!r}: must be {bound}")


def validate_config(config: RMFCConfig) -> RMFCConfig:
    """Check every field of `config` against its bound (spec Sections 2-4); return it.

    Raises ConfigError naming the field and the bound broken, e.g.
    "reference.l1[0] = 1.0: must be < 0 (the reference model must be stable)".
    """
    n = config.n
    if not isinstance(n, int) or n < 1:
        raise ConfigError(f"n = {n!r}: must be an integer >= 1")
    if config.rule_base not in RULE_BASES:
        raise ConfigError(f"rule_base = {config.rule_base!r}: must be one of {RULE_BASES}")
    if len(config.labels) != 2 * n:
        raise ConfigError(
            f"labels has {len(config.labels)} entries: needs 2n = {2 * n} "
            "(one per input qbar_1..qbar_n, qdbar_1..qdbar_n)"
        )
    for k, lab in enumerate(config.labels):
        if lab.count < 1:
            raise ConfigError(f"labels[{k}].centres is empty: needs at least one label")
        if len(lab.widths) != lab.count:
            raise ConfigError(
                f"labels[{k}].widths has {len(lab.widths)} entries: needs one per centre "
                f"({lab.count})"
            )
        for j, m in enumerate(lab.centres):
            _finite(f"labels[{k}].centres[{j}]", m)
        _each(f"labels[{k}].widths", lab.widths, lambda a: math.isfinite(a) and a > 0, "> 0")
    if config.rule_base == "per-joint":
        counts = [config.labels[i].count * config.labels[n + i].count for i in range(n)]
        if len(set(counts)) != 1:
            raise ConfigError(
                f"labels: the per-joint rule base needs the same rule count K_i * K_(n+i) for "
                f"every joint (got {counts})"
            )

    ref = config.reference
    for name in ("l1", "l2", "amplitude", "frequency", "phase", "q0", "qd0"):
        _length(f"reference.{name}", getattr(ref, name), n)
    _each("reference.l1", ref.l1, lambda v: v < 0, "< 0 (the reference model must be stable)")
    _each("reference.l2", ref.l2, lambda v: v < 0, "< 0 (the reference model must be stable)")

    ad = config.adaptation
    for name in ("q_weight", "r_beta", "r_omega", "r_vartheta", "d0", "beta_max",
                 "omega_min", "omega_max", "vartheta0", "vartheta_max"):
        _length(f"adaptation.{name}", getattr(ad, name), n)
    for name in ("sigma1", "sigma2", "eps", "eps_theta", "vartheta_leak"):
        _finite(f"adaptation.{name}", getattr(ad, name))
    for name in ("q_weight", "r_beta", "r_omega", "r_vartheta", "beta_max", "vartheta_max"):
        _each(f"adaptation.{name}", getattr(ad, name), lambda v: v > 0, "> 0")
    _each("adaptation.d0", ad.d0, lambda v: v >= 0, ">= 0")
    for name in ("sigma1", "sigma2", "vartheta_leak"):
        if getattr(ad, name) < 0:
            raise ConfigError(f"adaptation.{name} = {getattr(ad, name)!r}: must be >= 0")
    if ad.eps <= 0:
        raise ConfigError(f"adaptation.eps = {ad.eps!r}: must be > 0")
    if ad.eps_theta <= 0:
        raise ConfigError(f"adaptation.eps_theta = {ad.eps_theta!r}: must be > 0")
    _each(
        "adaptation.omega_min", ad.omega_min, lambda v: v > ad.eps_theta,
        f"> adaptation.eps_theta = {ad.eps_theta!r} (so that ghat_i > 0 always)",
    )
    for k, (lo, hi) in enumerate(zip(ad.omega_min, ad.omega_max, strict=True)):
        if not lo < hi:
            raise ConfigError(
                f"adaptation.omega_max[{k}] = {hi!r}: must be > adaptation.omega_min[{k}] = {lo!r}"
            )
    for k, (v0, vmax) in enumerate(zip(ad.vartheta0, ad.vartheta_max, strict=True)):
        if abs(v0) > vmax:
            raise ConfigError(
                f"adaptation.vartheta0[{k}] = {v0!r}: must lie in "
                f"[-vartheta_max, vartheta_max] = [{-vmax!r}, {vmax!r}]"
            )

    dist = config.disturbance
    if len(dist.velocity_gain) != n:
        raise ConfigError(
            f"disturbance.velocity_gain has {len(dist.velocity_gain)} rows: needs n = {n}"
        )
    for i, row in enumerate(dist.velocity_gain):
        _length(f"disturbance.velocity_gain[{i}]", row, n)
    _length("disturbance.time_amplitude", dist.time_amplitude, n)
    _finite("disturbance.time_frequency", dist.time_frequency)

    noise = config.noise
    _finite("noise.low", noise.low)
    _finite("noise.high", noise.high)
    if not noise.low <= noise.high:
        raise ConfigError(f"noise.high = {noise.high!r}: must be >= noise.low = {noise.low!r}")
    if not (math.isfinite(noise.period) and noise.period > 0):
        raise ConfigError(f"noise.period = {noise.period!r}: must be > 0")
    return config


def paper_config_for_joints(
    n: int, rule_base: str = "grid", labels: Labels | None = None
) -> RMFCConfig:
    """The paper's configuration stretched to n joints, each per-joint value cycled over the
    paper's two (joint 3 gets joint 1's, ...). For synthetic n-joint checks and benchmarks of
    the code generation; a real arm gets its own values from `rmfc_codegen.design`."""
    base = paper_config()

    def cyc(values: tuple) -> tuple:
        return tuple(values[i % len(values)] for i in range(n))

    ref, ad, dist = base.reference, base.adaptation, base.disturbance
    per_joint_ref = ("l1", "l2", "amplitude", "frequency", "phase", "q0", "qd0")
    per_joint_ad = ("q_weight", "r_beta", "r_omega", "r_vartheta", "d0", "beta_max",
                    "omega_min", "omega_max", "vartheta0", "vartheta_max")
    return replace(
        base,
        n=n,
        rule_base=rule_base,
        labels=(labels or Labels(),) * (2 * n),
        reference=replace(ref, **{k: cyc(getattr(ref, k)) for k in per_joint_ref}),
        adaptation=replace(ad, **{k: cyc(getattr(ad, k)) for k in per_joint_ad}),
        disturbance=replace(
            dist,
            velocity_gain=tuple(cyc(dist.velocity_gain[i % 2]) for i in range(n)),
            time_amplitude=cyc(dist.time_amplitude),
        ),
    )
