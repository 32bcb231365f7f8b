"""The RMFC closed loop of the paper's two-link arm (full grid, N = 625) written in Numba as a
performance-minded user would: the peer the C driver is timed against (issue #13).

    python3 benchmarks/numba_loop.py        # check against reference_numpy.rhs, time 2 s

Needs the benchmark extra (`pip install '.[bench]'`, i.e. numba); the package never imports
it. The equations are `rmfc_codegen/reference_numpy.py`'s (spec Sections 1-5); the plant is
the textbook closed form of the paper arm (`reference_twolink.TwoLinkArm`, which the tests
prove equal to the derived model to 1e-12). How it is written:

- one `@njit` right-hand side; the 20 memberships computed once per evaluation, the 625
  firing strengths formed in one nest of four loops (first input slowest, as
  `reference_numpy.kron_all`), and phi, fhat_1, fhat_2, ghat_1, ghat_2 summed in that same
  pass (`fastmath`: LLVM may reassociate the sums into vector lanes);
- the adaptation law as one loop per active joint over its 2N + 1 parameters (raw law,
  sigma-modification and smooth projection fused);
- a fixed-step classical RK4 loop in `@njit`, no allocation inside it, which skips a joint's
  theta span in the RK4 passes while its dead zone holds (its increments are exact zeros), as
  the generated C driver does; records every `every` steps, the box violation after each
  step that moved theta.
"""

from __future__ import annotations

import math
import sys
import time
from pathlib import Path

import numpy as np
from numba import njit

sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).parent.resolve()]

# Record layout, as the driver's: [q, qd, qM, qdM, vartheta, tau, ghat] (n each).
RECORD_WIDTH = 14


class NumbaLoop:
    """The constants of one closed loop (paper arm, grid rule base, n = 2), as flat arrays."""

    def __init__(self, config, theta0, arm=None) -> None:
        from rmfc_codegen import reference_numpy as rn

        if config.n != 2 or config.rule_base != "grid":
            raise ValueError("the Numba loop is written for the paper's n = 2 grid")
        ncl = rn.make_closed_loop(config, rn.TwoLinkArm.paper(), theta0)
        if ncl.rules != 625 or any(c.size != 5 for c in ncl.centres):
            raise ValueError("the Numba loop is written for 5 labels per input (N = 625)")
        arm = arm or rn.TwoLinkArm.paper()
        ad = config.adaptation
        self.ncl = ncl
        self.n_x = ncl.n_x
        self.cen = np.array(ncl.centres)
        self.inv_w = 1.0 / np.array(ncl.widths)
        # per joint: l1, l2, amplitude, frequency, phase, pb0, pb1, 1/r_beta, 1/r_omega,
        # beta_max, omega_min, omega_max, vartheta_max, d0, vartheta0, r_vartheta
        self.jp = np.array([
            ncl.l1, ncl.l2, ncl.amplitude, ncl.frequency, ncl.phase, ncl.pb[:, 0], ncl.pb[:, 1],
            1.0 / np.asarray(ad.r_beta, float), 1.0 / np.asarray(ad.r_omega, float),
            np.asarray(ad.beta_max, float), np.asarray(ad.omega_min, float),
            np.asarray(ad.omega_max, float), ncl.vartheta_hi, ncl.d0, ncl.vartheta0,
            np.asarray(ad.r_vartheta, float),
        ]).T.copy()
        self.sc = np.array([ad.eps, ad.sigma1, ad.sigma2, ad.eps_theta, ncl.time_frequency])
        self.vgain = np.ascontiguousarray(ncl.velocity_gain)
        self.tamp = np.ascontiguousarray(ncl.time_amplitude)
        m1, m2 = arm.m
        l1, l2 = arm.l
        r1, r2 = 0.5 * l1, 0.5 * l2
        g0 = arm.gravity_accel
        # H = [[a + b c2, d + e c2], [., f]], C qd = k sin(q2) [-(2 qd1 qd2 + qd2^2), qd1^2],
        # g = [g1 cos(q1) + g2 cos(q1 + q2), g2 cos(q1 + q2)]
        self.arm = np.array([
            m1 * r1**2 + m2 * (l1**2 + r2**2) + arm.J[0] + arm.J[1], 2.0 * m2 * l1 * r2,
            m2 * r2**2 + arm.J[1], m2 * l1 * r2, m2 * r2**2 + arm.J[1], m2 * l1 * r2,
            (m1 * r1 + m2 * l1) * g0, m2 * r2 * g0,
        ])
        self.anchor = np.ascontiguousarray(ncl.theta0.ravel())
        self.mu = np.empty(625)
        self.aux = np.empty(32)
        self.flags = np.zeros(2, dtype=np.int64)

    def rhs(self, x, t, noise=None) -> np.ndarray:
        out = np.zeros(self.n_x)
        nz = np.zeros(4) if noise is None else np.asarray(noise, float)
        rhs_nb(np.asarray(x, float), float(t), nz, self.anchor, self.cen, self.inv_w, self.jp,
               self.sc, self.vgain, self.tamp, self.arm, out, self.mu, self.aux, self.flags)
        return out

    def initial_state(self, theta0) -> np.ndarray:
        return self.ncl.initial_state(theta0)

    def simulate(self, x0, horizon: float, step: float, every: int):
        """RK4 over `horizon`: (records (rows x 14), x_final, box_max, evaluations with some
        joint adapting)."""
        steps = int(round(horizon / step))
        x = np.array(x0, float)
        rows = steps // every + 1
        out = np.empty((rows, RECORD_WIDTH))
        work = np.zeros((4, self.n_x))
        box = np.zeros(1)
        counts = np.zeros(2, dtype=np.int64)
        drive_nb(x, step, steps, every, out, box, work, self.anchor, self.cen, self.inv_w,
                 self.jp, self.sc, self.vgain, self.tamp, self.arm, self.mu, self.aux,
                 self.flags, counts)
        self.joint_evaluations_adapting = int(counts[1])
        return out, x, float(box[0]), int(counts[0])


@njit(cache=True, fastmath=True)
def rhs_nb(x, t, nz, anchor, cen, inv_w, jp, sc, vgain, tamp, arm, out, mu, aux, flags):
    """xdot into out; aux[:4] = [tau_1, tau_2, ghat_1, ghat_2]; flags[i] = 1 if joint i adapts.
    The theta span of a joint that does not adapt is left untouched (it is 0 by the law)."""
    nr = 625
    nt = 2 * nr + 1
    # scratch in aux (no allocation): [tau (2), ghat (2), memberships (20), xbar (4), s (2),
    # varphi (2)]
    memb = aux[4:24].reshape((4, 5))
    xb = aux[24:28]
    s = aux[28:30]
    vphi = aux[30:32]
    tau = aux[0:2]
    for k in range(4):
        xb[k] = x[k] + nz[k]
        for lab in range(5):
            d = xb[k] - cen[k, lab]
            memb[k, lab] = math.exp(-d * d * inv_w[k, lab])
    o0 = 8
    o1 = 8 + nt
    phi = 0.0
    f0 = 0.0
    f1 = 0.0
    g0 = 0.0
    g1 = 0.0
    j = 0
    for a in range(5):
        for b in range(5):
            ab = memb[0, a] * memb[1, b]
            for c in range(5):
                abc = ab * memb[2, c]
                for d in range(5):
                    mu[j] = abc * memb[3, d]
                    j += 1
    # one flat pass for the five sums: fastmath lets LLVM split them into vector lanes
    for j in range(nr):
        m = mu[j]
        phi += math.sqrt(m * (1.0 - m))
        f0 += x[o0 + j] * m
        f1 += x[o1 + j] * m
        g0 += x[o0 + nr + j] * m
        g1 += x[o1 + nr + j] * m
    eps, sigma1, sigma2, eps_t, tf = sc[0], sc[1], sc[2], sc[3], sc[4]
    # plant: tau + Delta -> qdd (Cramer's rule on the 2x2 H)
    fh = (f0, f1)
    gh = (g0 + x[o0 + 2 * nr], g1 + x[o1 + 2 * nr])
    for i in range(2):
        ell = jp[i, 0] * xb[i] + jp[i, 1] * xb[2 + i] + jp[i, 2] * math.sin(jp[i, 3] * t
                                                                        + jp[i, 4])
        s[i] = jp[i, 5] * (xb[i] - x[4 + i]) + jp[i, 6] * (xb[2 + i] - x[6 + i])
        vphi[i] = math.tanh(s[i] * phi / eps)
        tau[i] = (ell - fh[i] - vphi[i] * x[8 + 2 * nt + i] * phi) / gh[i]
        aux[2 + i] = gh[i]
    sq0, sq1 = math.sin(x[2]), math.sin(x[3])
    st = math.sin(tf * t)
    u0 = tau[0] + vgain[0, 0] * sq0 + vgain[0, 1] * sq1 + tamp[0] * st
    u1 = tau[1] + vgain[1, 0] * sq0 + vgain[1, 1] * sq1 + tamp[1] * st
    c2, s2 = math.cos(x[1]), math.sin(x[1])
    c1, c12 = math.cos(x[0]), math.cos(x[0] + x[1])
    h11 = arm[0] + arm[1] * c2
    h12 = arm[2] + arm[3] * c2
    h22 = arm[4]
    kk = arm[5] * s2
    r0 = u0 + kk * (2.0 * x[2] * x[3] + x[3] * x[3]) - arm[6] * c1 - arm[7] * c12
    r1 = u1 - kk * x[2] * x[2] - arm[7] * c12
    det = h11 * h22 - h12 * h12
    out[0] = x[2]
    out[1] = x[3]
    out[2] = (h22 * r0 - h12 * r1) / det
    out[3] = (h11 * r1 - h12 * r0) / det
    out[4] = x[6]
    out[5] = x[7]
    for i in range(2):
        out[6 + i] = (jp[i, 0] * x[4 + i] + jp[i, 1] * x[6 + i]
                      + jp[i, 2] * math.sin(jp[i, 3] * t + jp[i, 4]))
    # adaptation (eqs. 24-28): one fused loop per joint outside its dead zone
    for i in range(2):
        si = s[i]
        vt = x[8 + 2 * nt + i]
        if si * si <= jp[i, 13] * jp[i, 13]:
            flags[i] = 0
            out[8 + 2 * nt + i] = 0.0
            continue
        flags[i] = 1
        o = 8 + i * nt
        oa = i * nt
        rb, ro, bmax, omin, omax = jp[i, 7], jp[i, 8], jp[i, 9], jp[i, 10], jp[i, 11]
        ts = tau[i] * si
        for jj in range(nr):  # beta
            th = x[o + jj]
            raw = rb * (mu[jj] * si - sigma1 * (th - anchor[oa + jj]))
            dist = max(th - bmax, 0.0) if raw > 0.0 else max(-bmax - th, 0.0)
            out[o + jj] = raw * (1.0 - min(1.0, dist / eps_t))
        for jj in range(nr + 1):  # omega, the always-firing rule last
            th = x[o + nr + jj]
            w = mu[jj] * ts if jj < nr else ts
            raw = ro * (w - sigma1 * (th - anchor[oa + nr + jj]))
            dist = max(th - omax, 0.0) if raw > 0.0 else max(omin - th, 0.0)
            out[o + nr + jj] = raw * (1.0 - min(1.0, dist / eps_t))
        raw = (phi * vphi[i] * si - sigma2 * (vt - jp[i, 14])) / jp[i, 15]
        vmax = jp[i, 12]
        dist = max(vt - vmax, 0.0) if raw > 0.0 else max(-vmax - vt, 0.0)
        out[8 + 2 * nt + i] = raw * (1.0 - min(1.0, dist / eps_t))


@njit(cache=True, fastmath=True)
def _box(x, jp):
    """Largest distance of theta or vartheta outside its box (0 inside)."""
    nr = 625
    nt = 2 * nr + 1
    v = 0.0
    for i in range(2):
        o = 8 + i * nt
        for jj in range(nr):
            v = max(v, x[o + jj] - jp[i, 9], -jp[i, 9] - x[o + jj])
        for jj in range(nr, nt):
            v = max(v, x[o + jj] - jp[i, 11], jp[i, 10] - x[o + jj])
        vt = x[8 + 2 * nt + i]
        v = max(v, vt - jp[i, 12], -jp[i, 12] - vt)
    return v


@njit(cache=True)
def _record(row, x, aux):
    """One record [q, qd, qM, qdM, vartheta, tau, ghat] of x (aux from its rhs_nb)."""
    row[:8] = x[:8]
    row[8:10] = x[x.size - 2:]
    row[10:14] = aux[:4]


@njit(cache=True, fastmath=True)
def drive_nb(x, h, steps, every, rec, box, work, anchor, cen, inv_w, jp, sc, vgain, tamp, arm,
             mu, aux, flags, counts):
    """Classical RK4, x in place; the theta span of joint i is skipped in a stage's passes
    while flags[i] = 0 (the driver's `sync`/`live` bookkeeping). counts[0] += evaluations
    in which some joint adapted, counts[1] += (evaluation, joint) pairs adapting."""
    nr = 625
    nt = 2 * nr + 1
    nx = x.size
    acc, xs, k, scratch = work[0], work[1], work[2], work[3]
    nz = np.zeros(4)
    live = np.zeros(2, dtype=np.int64)  # allocated once, before the step loop
    sync = np.zeros(2, dtype=np.int64)
    rest_hi = nx - 2  # vartheta (last 2) is not gated: its derivative is always written
    n_rec = 0
    half = 0.5 * h
    sixth = h / 6.0
    box[0] = max(box[0], _box(x, jp))
    for step in range(steps):
        t = step * h
        if step % every == 0:
            rhs_nb(x, t, nz, anchor, cen, inv_w, jp, sc, vgain, tamp, arm, scratch, mu, aux,
                   flags)
            _record(rec[n_rec], x, aux)
            n_rec += 1
        moved = False
        for stage in range(4):
            ts = t if stage == 0 else (t + half if stage < 3 else t + h)
            src = x if stage == 0 else xs
            tgt = acc if stage == 0 else k
            rhs_nb(src, ts, nz, anchor, cen, inv_w, jp, sc, vgain, tamp, arm, tgt, mu, aux,
                   flags)
            if flags[0] or flags[1]:
                counts[0] += 1
            counts[1] += flags[0] + flags[1]
            cst = half if stage < 2 else h
            # the ungated entries: 0:8 and the two vartheta
            for seg in range(2):
                a0 = 0 if seg == 0 else rest_hi
                b0 = 8 if seg == 0 else nx
                for i in range(a0, b0):
                    if stage == 0:
                        xs[i] = x[i] + half * acc[i]
                    elif stage < 3:
                        acc[i] += 2.0 * k[i]
                        xs[i] = x[i] + cst * k[i]
                    else:
                        x[i] += sixth * (acc[i] + k[i])
            for j in range(2):
                a0 = 8 + j * nt
                b0 = a0 + nt
                if stage < 3:
                    if flags[j]:
                        if stage > 0:
                            if live[j]:
                                for i in range(a0, b0):
                                    acc[i] += 2.0 * k[i]
                            else:
                                for i in range(a0, b0):
                                    acc[i] = 2.0 * k[i]
                        live[j] = 1
                        for i in range(a0, b0):
                            xs[i] = x[i] + cst * tgt[i]
                        sync[j] = 0
                    else:
                        if stage == 0:
                            live[j] = 0
                        if not sync[j]:
                            for i in range(a0, b0):
                                xs[i] = x[i]
                        sync[j] = 1
                else:
                    if flags[j]:
                        if live[j]:
                            for i in range(a0, b0):
                                x[i] += sixth * (acc[i] + k[i])
                        else:
                            for i in range(a0, b0):
                                x[i] += sixth * k[i]
                        sync[j] = 0
                        moved = True
                    elif live[j]:
                        for i in range(a0, b0):
                            x[i] += sixth * acc[i]
                        sync[j] = 0
                        moved = True
        if moved or acc[rest_hi] + k[rest_hi] != 0 or acc[rest_hi + 1] + k[rest_hi + 1] != 0:
            box[0] = max(box[0], _box(x, jp))
    if steps % every == 0:
        t = steps * h
        rhs_nb(x, t, nz, anchor, cen, inv_w, jp, sc, vgain, tamp, arm, scratch, mu, aux, flags)
        _record(rec[n_rec], x, aux)


# Operations of one rhs_nb evaluation, counted from its loop bodies (each +, -, *, /, compare,
# min, max, sqrt, exp, sin, cos, tanh is one), and of drive_nb's passes:
NUMBA_MEMBERSHIP_OPS = 4 * 5 * 4  # 4 inputs x 5 labels: -d, * d, * 1/w, exp
NUMBA_FIRING_OPS = 25 + 125 + 625  # the products of the four-deep nest
NUMBA_SUM_OPS_PER_RULE = 4 + 8  # phi: m (1 - m) (2), sqrt, + ; four dots: * and + each
NUMBA_SCALAR_OPS = 110  # ell, s, varphi, tau, Delta and the plant (Cramer) for both joints
NUMBA_RATE_OPS_PER_ENTRY = 12  # raw (5), dist (3: compare, -, max), 1 - min(1, dist/eps), *
NUMBA_RK4_OPS_PER_ENTRY_STEP = 13  # 2 + (2 + 2) + (2 + 2) + 3 over the four stages
NUMBA_BOX_OPS_PER_ENTRY_STEP = 4  # two differences and two max per entry of theta


def numba_ops(rules: int, n_theta: int, n_x: int, n: int, adapting: float) -> float:
    """Operations drive_nb executes per evaluation, from the counts above, when a fraction
    `adapting` of the (evaluation, joint) pairs adapts (its theta span runs the rate, RK4 and
    box passes; the other spans are skipped)."""
    base = (NUMBA_MEMBERSHIP_OPS + NUMBA_FIRING_OPS + NUMBA_SUM_OPS_PER_RULE * rules
            + NUMBA_SCALAR_OPS + NUMBA_RK4_OPS_PER_ENTRY_STEP * (n_x - n * n_theta) / 4)
    per_joint = n_theta * (NUMBA_RATE_OPS_PER_ENTRY
                           + (NUMBA_RK4_OPS_PER_ENTRY_STEP + NUMBA_BOX_OPS_PER_ENTRY_STEP) / 4)
    return base + adapting * n * per_joint


def check_rhs(loop: NumbaLoop, plant, theta0, trials: int = 200, seed: int = 0) -> float:
    """Max relative difference (|d| / max(1, |ref|), entrywise) of the Numba rhs from
    `reference_numpy.rhs` around `plant` at random states: near the reference start, theta
    within its box, half of them with d0 = 0 so that both joints adapt."""
    import dataclasses

    from rmfc_codegen import reference_numpy as rn

    config = loop.ncl.config
    rng = np.random.default_rng(seed)
    worst = 0.0
    ncl_ref = rn.make_closed_loop(config, plant, theta0)
    x0 = loop.initial_state(theta0)
    zero = dataclasses.replace(config, adaptation=dataclasses.replace(config.adaptation,
                                                                      d0=(0.0, 0.0)))
    loop0 = NumbaLoop(zero, theta0)
    ref0 = rn.make_closed_loop(zero, plant, theta0)
    for trial in range(trials):
        x = x0.copy()
        x[:8] += rng.normal(0.0, 1.0, 8)
        th = x[8:-2].reshape(2, -1)
        th += rng.normal(0.0, 0.01, th.shape) * np.maximum(np.abs(th), 1e-3)
        x[-2:] *= rng.uniform(0.5, 1.5, 2)
        t = rng.uniform(0.0, 20.0)
        nb, ref = (loop, ncl_ref) if trial % 2 else (loop0, ref0)
        a, b = nb.rhs(x, t), ref.rhs(x, t)
        worst = max(worst, float(np.max(np.abs(a - b) / np.maximum(1.0, np.abs(b)))))
    return worst


def main() -> None:
    import derive
    from rmfc_codegen import initialise
    from rmfc_codegen.config import paper_config

    config = paper_config()
    theta0 = initialise.random_theta0(config, 0)
    loop = NumbaLoop(config, theta0)
    plant = derive.derive_dynamics(derive.paper_arm())
    err = check_rhs(loop, plant, theta0)
    print(f"rhs against reference_numpy.rhs (derived plant): max relative error {err:.2e}")
    x0 = loop.initial_state(theta0)
    loop.simulate(x0, 0.01, 1.5625e-5, 64)
    t0 = time.perf_counter()
    rec, _, box, active = loop.simulate(x0, 2.0, 1.5625e-5, 64)
    print(f"2 s at 1/64 ms: {time.perf_counter() - t0:.3f} s wall, {active} adapting "
          f"evaluations, box violation {box:.1e}, q(2) = {rec[-1, :2]}")


if __name__ == "__main__":
    main()
