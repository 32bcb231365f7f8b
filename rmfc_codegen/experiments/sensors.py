"""Sensors and timing of a sampled loop (issue 11, item 2), as CasADi expressions folded
into the period of `sampled_loop.casadi_run`.

- Encoder quantisation (`Sampled.quantisation`, counts per revolution): the controller sees
  qbar = delta round((q + n_p) / delta), delta = 2 pi / counts, and a velocity estimated
  from the quantised positions, a backward difference through the first-order filter
  1 / (T_f s + 1) discretised by backward Euler: qd_k = qd_{k-1} + a ((qbar_k - qbar_{k-1})
  / Ts - qd_{k-1}), a = Ts / (T_f + Ts), T_f = VELOCITY_FILTER_TIME (the paper's velocity
  noise n_v does not enter: the velocity is estimated, its noise comes from n_p).
- Computation delay (`Sampled.delay`, k samples): the torque computed at sample j is applied
  over period j + k; before that the actuators get 0 (a FIFO of k torques).
Without either, the measurement is q + n_p, qd + n_v and the torque applies at once, the
loop of `export.sampled_step` as before.

The sensor state carried from period to period is [qbar_{k-1} (n); qd_{k-1} (n); FIFO (k n)].
"""

from __future__ import annotations

import math

import casadi as ca
import numpy as np

VELOCITY_FILTER_TIME = 2e-3  # s: T_f of the velocity estimate (a 80 Hz corner)


def quantum(counts: int) -> float:
    """The encoder's step in rad: 2 pi / counts."""
    return 2.0 * math.pi / counts


def sensor_size(n: int, quantisation: int | None, delay: int) -> int:
    """Entries of the sensor state (module docstring); 0 without quantisation or delay."""
    return (2 * n if quantisation else 0) + delay * n


def initial_sensor_state(q0: np.ndarray, quantisation: int | None, delay: int) -> np.ndarray:
    """Sensor state at t = 0: the quantised q0, a velocity estimate of 0, an empty FIFO."""
    n = q0.size
    parts = []
    if quantisation:
        d = quantum(quantisation)
        parts += [d * np.floor(q0 / d + 0.5), np.zeros(n)]
    parts.append(np.zeros(delay * n))
    return np.concatenate(parts)


def measure(q: ca.MX, qd: ca.MX, noise: ca.MX, sensor: ca.MX, quantisation: int | None,
            sample_time: float) -> tuple[ca.MX, ca.MX]:
    """(xbar, sensor state of the measurement part) at one sample (module docstring)."""
    n = q.numel()
    if not quantisation:
        return ca.vertcat(q + noise[:n], qd + noise[n:]), ca.MX(0, 1)
    d = quantum(quantisation)
    qbar = d * ca.floor((q + noise[:n]) / d + 0.5)
    q_prev, qd_prev = sensor[:n], sensor[n: 2 * n]
    a = sample_time / (VELOCITY_FILTER_TIME + sample_time)
    qd_est = qd_prev + a * ((qbar - q_prev) / sample_time - qd_prev)
    return ca.vertcat(qbar, qd_est), ca.vertcat(qbar, qd_est)


def delayed(tau: ca.MX, sensor: ca.MX, quantisation: int | None,
            delay: int) -> tuple[ca.MX, ca.MX]:
    """(torque applied now, FIFO after this sample): tau itself without a delay."""
    if not delay:
        return tau, ca.MX(0, 1)
    n = tau.numel()
    fifo = sensor[(2 * n if quantisation else 0):]
    return fifo[:n], ca.vertcat(fifo[n:], tau)
