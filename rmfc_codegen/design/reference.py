"""The reference model of an arbitrary arm (eq. 3), chosen from its joint ranges.

The paper fixes its reference model for one two-link arm; for any other arm each joint gets
qdd_M = l1 q_M + l2 qd_M + V sin(w t + phase), l1 = -w0^2, l2 = -2 zeta w0 (stable), V chosen
so that the steady-state excursion of q_M is REFERENCE_FRACTION of the joint's half range
(at most MAX_EXCURSION rad for a revolute joint, MAX_STROKE m for a prismatic one). A small
TOML file overrides any field (`read_reference_file`). `reference_path` samples it for the
defaults of `design.defaults`.

Centre. v has no constant term (eq. 3), so q_M swings about 0. A joint whose range keeps 0
too close to a limit for that swing (Panda joint 4, [-3.07, -0.07]; joint 6, [-0.02,
3.75]) gets a centre c_i, the middle of its range (`reference_centres`); the arm is then
designed and run with that joint measured from c_i (`derive.arm.shift_joint_zeros`:
q'_i = q_i - c_i, exact), so the same reference model swings about the middle of the range.
Measuring q from c_i is the offset of the reference written into the joint's coordinate,
which also centres the fuzzy labels (eq. 4) on the swing.
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import Any

import numpy as np

from rmfc_codegen.config import ReferenceModel
from rmfc_codegen.errors import ArmSetupError

DEFAULT_REVOLUTE_RANGE = (-math.pi, math.pi)  # rad, when the arm file gives no limits
DEFAULT_PRISMATIC_RANGE = (-0.25, 0.25)  # m
REFERENCE_FRACTION = 0.35  # steady-state excursion of q_M / half range of the joint
# A swing about 0 stays within this fraction of the distance from 0 to either limit, so the
# reference keeps a margin of 10 % of that distance inside the position limits.
LIMIT_MARGIN = 0.9
MAX_EXCURSION = 0.6  # rad: a revolute reference swings at most this far (paper: ~0.55)
MAX_STROKE = 0.1  # m: a prismatic reference swings at most this far
W0 = 2.0  # rad/s, natural frequency of the reference model (paper joint 2)
ZETA = 0.5  # damping ratio (paper: 0.5 on both joints)
# Frequencies and phases of v cycle like the paper's (0.8 pi, pi; sin, cos) so that
# neighbouring joints are not in step.
FREQUENCIES = (0.8 * math.pi, math.pi, 0.6 * math.pi)
PHASES = (0.0, 0.5 * math.pi)
PATH_HORIZON = 20.0  # s of reference path the defaults look at (the paper's horizon)
PATH_STEP = 0.01  # s between path samples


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


def arm_ranges(arm: Any) -> tuple[tuple[float, float], ...]:
    """`joint_ranges` of a derive Arm from its links' position limits (``range``, from the
    URDF's <limit lower upper> or the TOML field), the defaults where a link gives none."""
    return joint_ranges(arm.joint_types, tuple(link.range for link in arm.links))


# --- reference model -----------------------------------------------------------------------


def wanted_excursion(lo: float, hi: float, kind: str) -> float:
    """The steady-state excursion of q_M the default reference wants for a joint of range
    [lo, hi]: REFERENCE_FRACTION of the half range, at most MAX_EXCURSION (revolute) or
    MAX_STROKE (prismatic)."""
    cap = MAX_EXCURSION if kind == "revolute" else MAX_STROKE
    return min(REFERENCE_FRACTION * (hi - lo) / 2, cap)


def reference_centres(ranges: Sequence[tuple[float, float]], joint_types: Sequence[str]
                      ) -> tuple[float, ...]:
    """Per joint, the point the default reference swings about (module docstring): 0 when a
    swing of `wanted_excursion` about 0 keeps LIMIT_MARGIN of the distance from 0 to either
    limit, else the middle of the range (where the same swing keeps the most margin)."""
    out = []
    for (lo, hi), kind in zip(ranges, joint_types, strict=True):
        room = LIMIT_MARGIN * min(-lo, hi) if lo < 0 < hi else 0.0
        out.append(0.0 if room >= wanted_excursion(lo, hi, kind) else 0.5 * (lo + hi))
    return tuple(out)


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
    not contain 0 gets the largest excursion that fits, and `check_reference` says so; give
    such a joint the centre of `reference_centres` (module docstring) first."""
    n = len(ranges)
    l1, l2 = -W0 * W0, -2.0 * ZETA * W0
    amp, freq, phase = [], [], []
    for i, ((lo, hi), kind) in enumerate(zip(ranges, joint_types, strict=True)):
        w = FREQUENCIES[i % len(FREQUENCIES)]
        excursion = wanted_excursion(lo, hi, kind)
        if lo < 0 < hi:  # keep the swing about 0 inside the range
            excursion = min(excursion, LIMIT_MARGIN * -lo, LIMIT_MARGIN * hi)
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
    of it (the model is linear and smooth: 1 ms substeps are exact to ~1e-10 here).

    Eq. 3 is linear per joint, x' = A_i x + [0; v_i(t)], so one RK4 substep is
    x+ = R_i x + P0_i v(t) + Ph_i v(t + h/2) + P1_i v(t + h) with matrices from the RK4
    formulas (`_rk4_maps`); ten substeps fold into one map per sample and the forcing of all
    samples is formed at once, which leaves one 2 x 2 product per joint and sample (the
    same RK4 values to rounding, about 100 times faster than stage by stage)."""
    l1, l2 = np.asarray(ref.l1, float), np.asarray(ref.l2, float)
    amp, w, ph = np.asarray(ref.amplitude), np.asarray(ref.frequency), np.asarray(ref.phase)
    n = l1.size
    count = int(round(horizon / step)) + 1
    sub = 10
    h = step / sub
    a = np.zeros((n, 2, 2))
    a[:, 0, 1], a[:, 1, 0], a[:, 1, 1] = 1.0, l1, l2
    r, forcing = _rk4_maps(a, h)  # (n, 2, 2), (3, n, 2): the map of x, the columns of v
    # v at every substep's t, t + h/2, t + h of the samples' substeps
    tt = (np.arange(count)[:, None] * step + np.arange(sub)[None, :] * h).ravel()
    taus = np.stack([tt, tt + h / 2, tt + h])  # (3, count * sub)
    v = amp * np.sin(w * taus[..., None] + ph)  # (3, count * sub, n)
    u = np.einsum("snj,skn->knj", forcing, v).reshape(count, sub, n, 2)
    # ten substeps: x_{m+10} = R^10 x_m + sum_j R^(9 - j) u_j
    powers = [np.broadcast_to(np.eye(2), (n, 2, 2))]
    for _ in range(sub - 1):
        powers.append(np.einsum("nij,njk->nik", r, powers[-1]))
    per_sample = sum(np.einsum("nij,knj->kni", powers[sub - 1 - j], u[:, j]) for j in range(sub))
    r10 = np.einsum("nij,njk->nik", r, powers[-1])
    x = np.stack([np.asarray(ref.q0, float), np.asarray(ref.qd0, float)], axis=1)  # (n, 2)
    xs = np.empty((count, n, 2))
    for k in range(count):
        xs[k] = x
        x = np.einsum("nij,nj->ni", r10, x) + per_sample[k]
    q, qd = xs[:, :, 0], xs[:, :, 1]
    t = np.arange(count) * step
    qdd = l1 * q + l2 * qd + amp * np.sin(w * t[:, None] + ph)
    return ReferencePath(t, q, qd, qdd)


def _rk4_maps(a: np.ndarray, h: float) -> tuple[np.ndarray, np.ndarray]:
    """For x' = A x + e2 v (per joint, A (n x 2 x 2)), one classical RK4 step of size h as
    x+ = R x + sum_s F_s v_s over v at t, t + h/2, t + h: R (n x 2 x 2), F (3 x n x 2)."""
    def step(x: np.ndarray, f: np.ndarray) -> np.ndarray:  # x (n, 2), f (3, n, 2)
        def rhs(y: np.ndarray, g: np.ndarray) -> np.ndarray:
            return np.einsum("nij,nj->ni", a, y) + g
        k1 = rhs(x, f[0])
        k2 = rhs(x + h / 2 * k1, f[1])
        k3 = rhs(x + h / 2 * k2, f[1])
        k4 = rhs(x + h * k3, f[2])
        return x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)

    n = a.shape[0]
    zero_f, e = np.zeros((3, n, 2)), np.eye(2)
    r = np.stack([step(np.broadcast_to(e[c], (n, 2)), zero_f) for c in range(2)], axis=2)
    forcing = np.zeros((3, n, 2))
    for s_ in range(3):
        f = np.zeros((3, n, 2))
        f[s_, :, 1] = 1.0  # v enters the velocity row
        forcing[s_] = step(np.zeros((n, 2)), f)
    return r, forcing


def check_reference(path: ReferencePath, ranges: Sequence[tuple[float, float]],
                    source: str = "reference") -> None:
    """The reference must stay inside the joint ranges: ArmSetupError naming the joint."""
    for i, (lo, hi) in enumerate(ranges):
        low, high = float(path.qM[:, i].min()), float(path.qM[:, i].max())
        if low < lo or high > hi:
            raise ArmSetupError(
                f"{source}: joint {i + 1}'s reference q_M sweeps [{low:.4g}, {high:.4g}], "
                f"outside its range [{lo:.4g}, {hi:.4g}]: lower reference.amplitude[{i}] "
                "or change q0 (q_M swings about 0; `reference_centres` gives the joint a "
                "centre)")
