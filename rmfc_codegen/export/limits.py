"""The plausibility gate of the exported step and its time base (issue 16, items 2 and 5).

Owns no control law: the numbers the C wrapper of `templates/source.c.j2` checks a sample
against before the step runs, and the integer phase increments from which the float
package computes each joint's reference time.

Gate (per joint i; `default_limits`, overridable by `ExportOptions.q_min` ... and at run
time by NAME_set_limits):
- q_min_i <= qbar_i <= q_max_i: the joint's range (`design.joint_ranges`: the URDF or arm
  file's limits, else +-pi revolute, +-0.25 m prismatic) widened by Q_LIMIT_MARGIN of its
  width on each side, so that an overshoot past a limit is still controlled;
- |qdbar_i| <= qd_max_i = QD_LIMIT_FACTOR x the reference model's peak speed
  (`reference_peak_speed`);
- |qbar_i - q_last_i| <= (1 + missed) dq_max_i, q_last the last accepted sample, missed
  the samples refused since then, dq_max_i = JUMP_MARGIN x qd_max_i x Ts (the margin covers
  measurement noise: the paper's is up to 0.106 rad between two samples).

Time: k, the number of committed steps, is an unsigned 64-bit counter in the state. The
double package evaluates the reference at t = k Ts (exact to 1 ulp for 2^53 samples); the
float package at k Ts modulo the period P_i = 2 pi / w_i of v_i, as P_i frac(k c_i / 2^64)
with c_i = round(Ts / P_i 2^64) (`phase_increments`): integer arithmetic mod 2^64, so the
phase error after k samples is below k 2^-65 cycles (1e-12 rad at 10^8 samples) plus one
float rounding, however long the controller runs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from fractions import Fraction

import numpy as np

from rmfc_codegen.config import ReferenceModel
from rmfc_codegen.errors import ExportOptionsError

Q_LIMIT_MARGIN = 0.1  # of a joint's range, added below and above it
QD_LIMIT_FACTOR = 4.0  # qd_max = this x the reference model's peak speed
JUMP_MARGIN = 20.0  # dq_max = this x qd_max x Ts (noise and quantisation included)
REFERENCE_PERIODS = 4  # periods of the slowest v_i over which the peak speed is taken
REFERENCE_STEP = 1e-3  # s, RK4 step of that simulation
LIMIT_FIELDS = ("q_min", "q_max", "qd_max", "dq_max")


@dataclass(frozen=True)
class Limits:
    """The gate's bounds, one entry per joint (module docstring)."""

    q_min: tuple[float, ...]
    q_max: tuple[float, ...]
    qd_max: tuple[float, ...]
    dq_max: tuple[float, ...]


def reference_peak_speed(ref: ReferenceModel) -> np.ndarray:
    """max |qd_M_i| of the reference model from its initial state over REFERENCE_PERIODS
    periods of its slowest input (classical RK4; transient and steady state)."""
    l1, l2 = np.asarray(ref.l1, dtype=float), np.asarray(ref.l2, dtype=float)
    amp, w = np.asarray(ref.amplitude, dtype=float), np.asarray(ref.frequency, dtype=float)
    ph = np.asarray(ref.phase, dtype=float)
    slowest = min((x for x in w if x > 0), default=1.0)
    steps = int(math.ceil(REFERENCE_PERIODS * 2 * math.pi / slowest / REFERENCE_STEP))
    h = REFERENCE_STEP

    def rate(q, qd, t):
        return qd, l1 * q + l2 * qd + amp * np.sin(w * t + ph)

    q, qd = np.asarray(ref.q0, dtype=float), np.asarray(ref.qd0, dtype=float)
    peak = np.abs(qd)
    for k in range(steps):
        t = k * h
        k1 = rate(q, qd, t)
        k2 = rate(q + h / 2 * k1[0], qd + h / 2 * k1[1], t + h / 2)
        k3 = rate(q + h / 2 * k2[0], qd + h / 2 * k2[1], t + h / 2)
        k4 = rate(q + h * k3[0], qd + h * k3[1], t + h)
        q = q + h / 6 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0])
        qd = qd + h / 6 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1])
        peak = np.maximum(peak, np.abs(qd))
    return peak


def default_limits(
    ranges: tuple[tuple[float, float], ...], ref: ReferenceModel, sample_time: float
) -> Limits:
    """The gate's defaults from the joint ranges, the reference and Ts (module docstring)."""
    widths = [hi - lo for lo, hi in ranges]
    qd_max = QD_LIMIT_FACTOR * np.maximum(reference_peak_speed(ref), 1e-3)
    return Limits(
        q_min=tuple(lo - Q_LIMIT_MARGIN * w for (lo, _), w in zip(ranges, widths, strict=True)),
        q_max=tuple(hi + Q_LIMIT_MARGIN * w for (_, hi), w in zip(ranges, widths, strict=True)),
        qd_max=tuple(float(v) for v in qd_max),
        dq_max=tuple(float(JUMP_MARGIN * v * sample_time) for v in qd_max),
    )


def apply_overrides(limits: Limits, overrides: dict[str, object]) -> Limits:
    """`limits` with every non-None override (a tuple of n finite numbers) in place; the
    error names the option (--q-min, ...) and the bound it broke."""
    n = len(limits.q_min)
    values = {name: getattr(limits, name) for name in LIMIT_FIELDS}
    for name in LIMIT_FIELDS:
        given = overrides.get(name)
        if given is None:
            continue
        option = "--" + name.replace("_", "-")
        try:
            row = tuple(float(v) for v in given)
        except (TypeError, ValueError):
            raise ExportOptionsError(f"{option}: {given!r} is not a list of numbers") from None
        if len(row) != n or not all(math.isfinite(v) for v in row):
            raise ExportOptionsError(f"{option}: {given!r} must be {n} finite numbers")
        if name in ("qd_max", "dq_max") and not all(v > 0 for v in row):
            raise ExportOptionsError(f"{option}: {given!r} must be positive")
        values[name] = row
    out = Limits(**values)
    if not all(lo < hi for lo, hi in zip(out.q_min, out.q_max, strict=True)):
        raise ExportOptionsError(f"--q-min/--q-max: {out.q_min} must be below {out.q_max}")
    return out


def phase_increments(ref: ReferenceModel, sample_time: float) -> tuple[int, ...]:
    """c_i = round(Ts w_i / (2 pi) 2^64) mod 2^64: joint i's reference phase per sample in
    units of 2^-64 cycles (0 for w_i = 0), computed exactly from the two doubles."""
    two_pi = Fraction(2 * math.pi)
    out = []
    for w in ref.frequency:
        cycles = Fraction(sample_time) * Fraction(w) / two_pi
        out.append(round(cycles * 2**64) % 2**64)
    return tuple(out)


def reference_periods(ref: ReferenceModel) -> tuple[float, ...]:
    """P_i = 2 pi / w_i, the period of v_i (0 for w_i = 0: its time is then always 0)."""
    return tuple(2 * math.pi / w if w > 0 else 0.0 for w in ref.frequency)


def reduced_time(k: int, increment: int, period: float) -> float:
    """k Ts modulo P_i as the float package computes it, in double: P_i frac(k c_i / 2^64)
    (the top 48 bits of the fraction; the C rounds it to float)."""
    acc = (k * increment) % 2**64
    return period * ((acc >> 40) * 2.0**-24 + ((acc >> 16) & 0xFFFFFF) * 2.0**-48)
