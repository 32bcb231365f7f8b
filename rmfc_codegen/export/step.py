"""The controller's step over one sample period: the mathematics the exported C computes.

Once per period Ts the firmware passes the measurement xbar = [qbar; qdbar] and the time t;
the step returns the torque held over [t, t + Ts) and advances the controller's own state
z = [qM; qdM; theta; vartheta] (implicit: and [delta; s^], `state_size`) to t + Ts.
Measurement and torque held (zero-order hold):
- tau of eq. 15 from the start-of-period state, its robust term explicit (varphi =
  tanh(s phi / eps) of the measured s) or implicit (backward Euler, `discrete.
  implicit_varphi`, docs/discrete-rmfc.md), clamped to the effort limits where given;
- the reference model (eq. 3), which does not depend on the adaptation, by classical RK4
  (`rk4_reference`);
- theta and vartheta by forward Euler from the start-of-period values, i.e. with the same
  firing strengths, s_i, varphi_i and tau that produced the torque (eqs. 24-28 as a
  discrete-time adaptive law), held on a joint whose torque was clamped (anti-windup).

Two formulations, the same floating-point operations in the same order (the same bits,
tests/test_export.py, tests/test_export_implicit.py): `discrete.discrete_step` (with
`sampled_step` its explicit form), the reference of the tests and of `rmfc sampled
--controller casadi`, and `embedded_step`, what the C is generated from, laid out for a
small work array. `embedded_step` calls the same pure laws the controller's Functions are
built from (`rmfc_codegen.laws`: `sliding_variable`, `synthesis_input`, `control_law`,
`dead_zone`, `adaptation_gains`, `parameter_boxes`, `parameter_derivative`,
`vartheta_rate_raw`, `projection`), `rmfc_codegen.fuzzy`'s firing strengths and
`rmfc_codegen.discrete`'s implicit term and clamp; this module adds only the layout
(chunks, blocks, segments of z_next), no second copy of a law.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import casadi as ca
import numpy as np

from rmfc_codegen import discrete, laws
from rmfc_codegen.fuzzy import firing_strengths, membership, phi_term


def state_size(controller: object, discretisation: str = "explicit") -> int:
    """Entries of z = [qM; qdM; theta; vartheta] (2n + n(2N+1) + n), and for "implicit"
    also [delta; s^] (2n, `discrete.state_size`)."""
    return discrete.state_size(controller, discretisation)


def sampled_step(controller: object, sample_time: float) -> ca.Function:
    """step(z, xbar, t, theta0) -> (z_next, tau) over one sample period (module docstring):
    `discrete.discrete_step(controller, Ts, "explicit")`, the controller's public Functions
    (control, adaptation, reference) inlined into one flat MX graph, `cse` merging the
    firing strengths that control and adaptation both compute. The reference step of the
    explicit package; the exported C comes from `embedded_step` (its work array: 1.5k
    reals at N = 625 instead of this graph's 14k)."""
    return discrete.discrete_step(controller, sample_time, "explicit")


def clamp(x: ca.MX, lower: object, upper: object) -> ca.MX:
    """min(upper, max(lower, x)) component-wise (issue 16, item 1): the discrete update kept
    in its box whatever the input. In this argument order the exported C's comparisons
    (`ctext.HELPER_BODIES`: `x>y ? x : y`) pass a NaN x through, so the step's finite check
    still sees it; for finite x the result is exact (a select), the same bits everywhere."""
    return ca.fmin(upper, ca.fmax(lower, x))


def clamp_bounds(box: tuple[float, float], eps_theta: float) -> tuple[float, float]:
    """The box of the discrete update: [lower - eps_theta, upper + eps_theta], the band the
    continuous projection keeps (`laws.projection`: its derivative is 0 from eps_theta out)."""
    return box[0] - eps_theta, box[1] + eps_theta


def theta_box(controller: object,
              discretisation: str = "explicit") -> tuple[np.ndarray, np.ndarray]:
    """(lower, upper) of the whole state z that the step keeps (`clamp`): -inf / inf for
    qM and qdM, the boxes plus eps_theta for theta and vartheta (`discrete.step_box`, issue
    16, item 1), and -inf / inf for the implicit step's delta and s^ (the finite check alone
    covers them)."""
    lower, upper = discrete.step_box(controller)
    free = np.full(2 * controller.n, np.inf)
    memory = free if discretisation == "implicit" else free[:0]
    return (np.concatenate([-free, lower, -memory]), np.concatenate([free, upper, memory]))


def rk4_reference(
    reference: ca.Function, qm: ca.MX, qdm: ca.MX, t: ca.MX, h: float
) -> tuple[ca.MX, ca.MX]:
    """One classical RK4 step of the reference model (qM, qdM)' = reference(qM, qdM, t):
    `discrete.reference_step`, the one formulation of the CasADi and the exported step."""
    return discrete.reference_step(reference, qm, qdm, t, h)


def initial_z(controller: object, theta0: np.ndarray,
              discretisation: str = "explicit") -> np.ndarray:
    """z(0) = [qM0; qdM0; theta0; vartheta0] from the configuration (spec Section 2), and
    for "implicit" delta = s^ = 0 (`discrete.initial_z`)."""
    return discrete.initial_z(controller, theta0, discretisation)


# --- the embedded step: the same equations, laid out for a small work array -------------------

MAX_CHUNK = 8  # rules per call of the parameter-update kernel (straight-line SX code)

# Floor of the firing strengths, a parameter of the embedded step (issue 18, item 6): every
# membership degree and every partial product of the rule grid below it is taken as 0, so
# each value the step computes from them is 0 or at least floor^2, a normal number, and the
# step's speed does not depend on the FPU's flush-to-zero mode (far from the rule centres
# the firing strengths of a float step underflow into subnormals: 3x slower on x86). Float:
# 2^-62 (floor^2 = 4.7e-38 > FLT_MIN = 1.2e-38); the terms dropped change phi by at most
# N sqrt(floor) = 3e-7 at N = 625 and fhat, ghat by N floor |theta|. Double: 0, no floor,
# so that the double step keeps the bits of `sampled_step` (a double firing strength
# underflows only beyond (x - m)^2 / a = 708 for every rule, far outside the universe).
MU_FLOOR = {"float": 2.0**-62, "double": 0.0}


def min_exponent(floor: float) -> float:
    """The clamp of the Gaussians' exponent for `floor` > 0: floor(ln floor) - 1 (-44 for
    2^-62), so exp(clamp) < floor / e is still normal (7.8e-20 in float) and is floored to
    0 right after: every exponent the floor would zero anyway stops there, and exp never
    returns a subnormal (it did for (x - m)^2 / a > 87.3 in float: 20 subnormal results
    and 20 comparisons on them per step at x = (2.9, -2.9, 2.9, -2.9), issue 18)."""
    return float(math.floor(math.log(floor))) - 1.0


@dataclass(frozen=True, eq=False)
class EmbeddedStep:
    """The step as the firmware runs it: `function(z, xbar, t, theta0) -> (tau, seg_0, ..)`.

    t has one entry per joint, the time at which joint i's reference input v_i is evaluated
    (issue 16, item 5): the exported C passes t = k Ts to every joint in double (the same
    bits as `sampled_step` at t), and in float t modulo the period 2 pi / w_i of v_i, from
    the integer sample counter k (`reduced_time`), so the sine's argument stays below
    2 pi + phase_i however long the controller runs. A scalar t (CasADi repeats it) is the
    step of `sampled_step`.

    Output 0 is tau (clamped to the effort limits where given); output k in 1..len(segments)
    is the slice `segments[k - 1] = (start, length)` of z_next, written by the kernel
    straight into NAME_state.z_next (the segments cover z once). With effort limits
    (`saturation`), one more output: per joint 1 where the unclamped torque exceeded its
    limit (clamped, adaptation held), else 0. `functions`: every CasADi Function the step
    calls, by name.
    """

    function: ca.Function
    segments: tuple[tuple[int, int], ...]
    functions: dict[str, ca.Function]
    saturation: bool = False


def chunk_size(rules: int) -> int:
    """Rules per call of the parameter-update kernel: the largest divisor of N up to
    MAX_CHUNK (N = 625 or 25 -> 5, 81 -> 3), so that the map covers the rules exactly.

    The kernel is straight-line SX code on k rules (about 16 operations each), so the
    compiler keeps a chunk in registers: 5 measured fastest per byte of flash (gcc -O2,
    paper arm: k = 5 11.9 us and +4 kB Cortex-M4 text; k = 25 11.2 us and +20 kB; an MX
    kernel of vector passes on 25 rules 24.9 us)."""
    return max(d for d in range(1, min(rules, MAX_CHUNK) + 1) if rules % d == 0)


def parameter_update(
    v: ca.MX, v0: ca.MX, m: ca.MX, a: ca.MX, b: ca.MX, box: tuple[float, float], ad, ts: float
) -> ca.MX:
    """v + Ts * proj(m a - b (v - v0)): forward Euler of one block of theta (eqs. 24-27).

    The derivative is `laws.parameter_derivative`, as in the controller's adaptation law
    (`rmfc_codegen.controller.adaptation_law`: `laws.parameter_rate_raw` with the gains of
    `laws.adaptation_gains`, then `laws.projection`), so the same operations in the same
    order and the same bits as `sampled_step`; then `clamp`ed into the box plus eps_theta."""
    new = v + ts * laws.parameter_derivative(v, v0, m, a, b, box[0], box[1], ad.eps_theta)
    return clamp(new, *clamp_bounds(box, ad.eps_theta))


class _BlockKernels:
    """One switch per parameter box: if the joint adapts (gate 1), the chunked update
    mapped over the rules, else a clamped copy (inside the dead zone the update is exactly
    theta, `laws.dead_zone`, then `clamp`ed as the update is), so a joint in its dead zone
    costs a copy instead of ~15 passes."""

    def __init__(self, rules: int, ad, ts: float):
        self.rules, self.ad, self.ts = rules, ad, ts
        self.k = chunk_size(rules)
        self.functions: dict[str, ca.Function] = {}
        self._switch: dict[tuple[float, float], ca.Function] = {}

    def _make(self, box: tuple[float, float]) -> ca.Function:
        j, k, count = len(self._switch), self.k, self.rules // self.k
        v, v0, m = (ca.SX.sym(name, k) for name in ("v", "v0", "m"))
        a, b = ca.SX.sym("a"), ca.SX.sym("b")
        new = parameter_update(v, v0, m, a, b, box, self.ad, self.ts)
        update = ca.Function(f"theta_update{j}", [v, v0, m, a, b], [new])
        kept = clamp(v, *clamp_bounds(box, self.ad.eps_theta))  # the update's clamp alone
        keep = ca.Function(f"theta_keep{j}", [v, v0, m, a, b], [kept])
        self.functions.update({update.name(): update, keep.name(): keep})
        if count > 1:  # serial map: a C loop over the chunks, each call on k rules
            update, keep = update.map(count, "serial"), keep.map(count, "serial")
            self.functions.update({update.name(): update, keep.name(): keep})
        switch = ca.Function.if_else(f"theta_block{j}", update, keep)
        self.functions[switch.name()] = switch
        return switch

    def __call__(self, gate, v, v0, m, a, b, box: tuple[float, float]) -> ca.MX:
        """The updated block (k x N/k, column-major = rule order) of v (N entries)."""
        if box not in self._switch:
            self._switch[box] = self._make(box)
        count = self.rules // self.k
        rep = (lambda x: ca.repmat(x, 1, count)) if count > 1 else (lambda x: x)
        v, v0 = as_chunks(v, self.k), as_chunks(v0, self.k)
        return self._switch[box](gate, v, v0, m, rep(a), rep(b))


def as_chunks(x: ca.MX, k: int) -> ca.MX:
    """A column of N entries as a k x N/k matrix (same memory order; free in generated C)."""
    return ca.reshape(x, k, x.numel() // k)


def floored(x: ca.MX, floor: float) -> ca.MX:
    """x where x >= floor, else exactly 0 (a select in C, no arithmetic on a subnormal)."""
    return ca.if_else(x >= floor, x, 0)


def floored_firing_strengths(xbar: ca.MX, labels, base, floor: float) -> list[ca.MX]:
    """`fuzzy.firing_strengths` with every membership and partial product floored
    (`MU_FLOOR`), the Gaussians' exponent clamped at `min_exponent(floor)` first so that
    exp never underflows; floor 0: exactly `fuzzy.firing_strengths` (the same graph)."""
    if floor == 0:
        return firing_strengths(xbar, labels, base)
    cache: dict[tuple[int, ...], ca.MX] = {}
    low = min_exponent(floor)
    for inputs in base.inputs:
        if inputs in cache:
            continue
        out = floored(membership(xbar[inputs[0]], labels[inputs[0]], low), floor)
        for k in inputs[1:]:  # fuzzy.kron_vectors, one outer product per input
            v = floored(membership(xbar[k], labels[k], low), floor)
            outer = ca.mtimes(v, out.T)
            out = floored(ca.reshape(outer, outer.numel(), 1), floor)
        cache[inputs] = out
    return [cache[inputs] for inputs in base.inputs]


def embedded_step(controller: object, sample_time: float, mu_floor: float = 0.0,
                  discretisation: str = "explicit", effort: np.ndarray | None = None,
                  coupling: float = 1.0,
                  disturbance_gain: float = discrete.DISTURBANCE_GAIN) -> EmbeddedStep:
    """The step of `discrete.discrete_step(controller, Ts, discretisation, effort, coupling,
    disturbance_gain)` (explicit without effort: `sampled_step`), formulated for a small
    work array (docs/export.md).

    Same equations, same floating-point operations in the same order (so the same bits,
    checked by the tests), but: the firing strengths are one N-vector held as a k x N/k
    matrix and never copied ([mu; 1] is not formed: ghat_i = omega_i[:N] . mu +
    omega_i[N]); theta advances block by block through a small kernel mapped over chunks of
    k rules, each block written straight into z_next, so no N-vector of the adaptation law
    is live beyond one chunk; a joint inside its dead zone skips its update (a copy).
    "implicit": varphi of `discrete.implicit_varphi` (eq. 15's robust term by backward
    Euler, 12 unrolled Newton steps per joint) and z's two more segments delta, s^.
    `effort`: tau clamped (`discrete.anti_windup`), the hold of a saturated joint folded
    into its dead-zone gate (the block switch's "keep" branch: `discrete_step`'s bits).
    `mu_floor` > 0 floors the firing strengths (`MU_FLOOR`; 0: the bits of `sampled_step`).
    """
    discrete.check_discretisation(discretisation)
    config, n, rules = controller.config, controller.n, controller.rules
    n_th, ad, ts = controller.n_theta, config.adaptation, float(sample_time)
    z = ca.MX.sym("z", state_size(controller, discretisation))
    xbar = ca.MX.sym("xbar", 2 * n)
    t = ca.MX.sym("t", n)  # each joint's reference time (`time_inputs`)
    theta0 = ca.MX.sym("theta0", n * n_th)
    qm, qdm = z[:n], z[n : 2 * n]
    end = 2 * n + n * n_th  # theta ends, vartheta starts
    theta, vartheta = z[2 * n : end], z[end : end + n]
    qbar, qdbar = xbar[:n], xbar[n:]
    k = chunk_size(rules)

    def beta(x, i):
        return x[i * n_th : i * n_th + rules]

    def omega(x, i):  # the N rule entries of omega_i; entry N (the always-firing rule) apart
        return x[i * n_th + rules : (i + 1) * n_th - 1]

    def omega_last(x, i):
        return x[(i + 1) * n_th - 1]

    # rmfc_codegen.controller.controller_terms, with mu as a k x N/k matrix (a reshape of
    # the Kronecker product, no copy); dot and norm_1 run over the nonzeros in memory order
    # either way.
    strengths = floored_firing_strengths(xbar, config.labels, controller.rule_base, mu_floor)
    mu = [as_chunks(m, k) for m in strengths]
    phis = [phi_term(m) for m in mu]
    phi = ca.vertcat(*phis) if not controller.rule_base.shared else ca.repmat(phis[0], n, 1)
    s = laws.sliding_variable(qbar - qm, qdbar - qdm, controller.P)
    memory: list[ca.MX] = []
    if discretisation == "implicit":
        varphi, memory = discrete.implicit_varphi(
            controller, ts, s, phi, qbar - qm, qdbar - qdm, vartheta, z[end + n : end + 2 * n],
            z[end + 2 * n :], coupling, disturbance_gain)
    else:
        varphi = ca.tanh(s * phi / ad.eps)
    ell = laws.synthesis_input(qbar, qdbar, t, config.reference)
    fhat = ca.vertcat(*[ca.dot(as_chunks(beta(theta, i), k), mu[i]) for i in range(n)])
    ghat = ca.vertcat(
        *[ca.dot(as_chunks(omega(theta, i), k), mu[i]) + omega_last(theta, i) for i in range(n)]
    )
    tau = laws.control_law(ell, fhat, ghat, varphi * vartheta, phi)
    tau, hold = discrete.anti_windup(tau, effort)

    # rmfc_codegen.controller.adaptation_law (the same laws, gains first), block by block.
    blocks = _BlockKernels(rules, ad, ts)
    outputs = [tau]
    segments: list[tuple[int, int]] = []
    vartheta_next = []
    for i in range(n):
        s_i, tau_i = s[i], tau[i]
        gate = laws.dead_zone(s_i, ad.d0[i])
        if effort is not None:  # anti-windup: a saturated joint takes the "keep" branch
            gate = gate * hold[i]
        a_beta, b_beta, a_omega, b_omega = laws.adaptation_gains(gate, s_i, tau_i, ad, i)
        beta_box, omega_box = laws.parameter_boxes(ad, i)
        start = 2 * n + i * n_th
        outputs.append(
            blocks(gate, beta(theta, i), beta(theta0, i), mu[i], a_beta, b_beta, beta_box)
        )
        outputs.append(
            blocks(gate, omega(theta, i), omega(theta0, i), mu[i], a_omega, b_omega, omega_box)
        )
        outputs.append(
            parameter_update(
                omega_last(theta, i),
                omega_last(theta0, i),
                1.0,
                a_omega,
                b_omega,
                omega_box,
                ad,
                ts,
            )
        )
        segments += [(start, rules), (start + rules, rules), (start + 2 * rules, 1)]
        raw_vartheta = laws.vartheta_rate_raw(
            gate, phi[i], varphi[i], s_i, vartheta[i], ad.vartheta0[i], ad.sigma2, ad.r_vartheta[i],
            ad.vartheta_leak,
        )
        vartheta_dot = laws.projection(
            vartheta[i], raw_vartheta, -ad.vartheta_max[i], ad.vartheta_max[i], ad.eps_theta
        )
        vmax = clamp_bounds((-ad.vartheta_max[i], ad.vartheta_max[i]), ad.eps_theta)
        vartheta_next.append(clamp(vartheta[i] + ts * vartheta_dot, *vmax))
    qm_s, qdm_s = ca.MX.sym("qM", n), ca.MX.sym("qdM", n)
    rates = laws.reference_model(qm_s, qdm_s, t, config.reference)
    reference = ca.Function("reference_n", [qm_s, qdm_s, t], list(rates))
    qm_next, qdm_next = rk4_reference(reference, qm, qdm, t, ts)
    outputs += [ca.vertcat(*vartheta_next), qm_next, qdm_next, *memory]
    segments += [(end, n), (0, n), (n, n)]
    segments += [(end + n * (j + 1), n) for j in range(len(memory))]
    if effort is not None:
        outputs.append(1 - hold)  # the saturation flags (not a segment of z_next)
    function = ca.Function("step", [z, xbar, t, theta0], outputs, {"cse": True})
    return EmbeddedStep(function, tuple(segments), blocks.functions, effort is not None)
