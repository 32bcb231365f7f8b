"""The RMFC as CasADi Functions: controller (eq. 15), adaptation law (eqs. 24-28) and the
closed loop with the plant, the reference model (eq. 3), the disturbance and the measurement
noise (spec Sections 2-4).

Every law is a small pure function from MX expressions to MX expressions; `build_controller`
and `build_closed_loop` assemble them once into Functions. The closed loop computes the
firing strengths once per call and shares them between the control law and the adaptation
law, and all rule-level work is vectorised (dot products with slices of theta), so the
generated C is loops over N and its size does not grow with N. A joint inside its dead zone
skips its rule-level adaptation (a short-circuiting switch; the derivatives are exactly 0
there), and the C is generated from a second formulation of rhs/outputs whose rule sums run
in one fused pass (`ordered_sums`); every formulation performs the same floating-point
operations in the same order, so all give the same bits.

Layout (joint-major): theta = [theta_1; ..; theta_n], theta_i = [beta_i (N); omega_i (N+1)];
closed-loop state x = [q; qd; qM; qdM; theta; vartheta] (n_x = 4n + n(2N+1) + n).
Every Function of the closed loop takes (x, t, noise, p): noise = [n_p; n_v] (2n), the
measurement noise held over the current noise period, and p = theta0 (n(2N+1)), the initial
parameters that the sigma-modification pulls toward (vartheta0 comes from the config).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import casadi as ca
import numpy as np

from rmfc_codegen.config import (
    Adaptation,
    Disturbance,
    ReferenceModel,
    RMFCConfig,
    validate_config,
)
from rmfc_codegen.fuzzy import RuleBase, firing_strengths, phi_summands, rule_base

# A plant is anything that maps (q, qd, tau, t) to qdd on CasADi symbols.
PlantFn = Callable[[ca.MX, ca.MX, ca.MX, ca.MX], ca.MX]


# --- error dynamics ------------------------------------------------------------------------


def error_matrix(l1: float, l2: float) -> np.ndarray:
    """A_i = [[0, 1], [l1_i, l2_i]] of the tracking-error dynamics (eq. 22 read as in spec
    Section 3: Hurwitz for l1, l2 < 0)."""
    return np.array([[0.0, 1.0], [l1, l2]])


def lyapunov_matrix(a: np.ndarray, q: np.ndarray) -> np.ndarray:
    """P solving A^T P + P A = -Q (Section IV, after eq. 28).

    Vectorised (column-major vec): (I kron A^T + A^T kron I) vec(P) = -vec(Q), a 4 x 4 solve
    for the 2 x 2 error dynamics; unique because A is Hurwitz."""
    m = a.shape[0]
    eye = np.eye(m)
    lhs = np.kron(eye, a.T) + np.kron(a.T, eye)
    p = np.linalg.solve(lhs, -q.reshape(-1, order="F")).reshape(m, m, order="F")
    return (p + p.T) / 2.0


def lyapunov_matrices(config: RMFCConfig) -> np.ndarray:
    """(n x 2 x 2) stack of P_i for Q_i = q_weight_i I."""
    ref, ad = config.reference, config.adaptation
    return np.stack(
        [
            lyapunov_matrix(error_matrix(ref.l1[i], ref.l2[i]), ad.q_weight[i] * np.eye(2))
            for i in range(config.n)
        ]
    )


# --- pure laws on MX expressions -----------------------------------------------------------


def reference_input(t: ca.MX, ref: ReferenceModel) -> ca.MX:
    """v(t), v_i = amplitude_i sin(frequency_i t + phase_i) (Section V)."""
    return ca.DM(list(ref.amplitude)) * ca.sin(
        ca.DM(list(ref.frequency)) * t + ca.DM(list(ref.phase))
    )


def reference_model(qm: ca.MX, qdm: ca.MX, t: ca.MX, ref: ReferenceModel) -> tuple[ca.MX, ca.MX]:
    """(qdM, qddM) with qddM = L1 qM + L2 qdM + v(t) (eq. 3)."""
    qddm = ca.DM(list(ref.l1)) * qm + ca.DM(list(ref.l2)) * qdm + reference_input(t, ref)
    return qdm, qddm


def synthesis_input(qbar: ca.MX, qdbar: ca.MX, t: ca.MX, ref: ReferenceModel) -> ca.MX:
    """ell = L1 qbar + L2 qdbar + v(t), the always-firing rule's recommendation (eq. 14)."""
    return ca.DM(list(ref.l1)) * qbar + ca.DM(list(ref.l2)) * qdbar + reference_input(t, ref)


def sliding_variable(e_pos: ca.MX, e_vel: ca.MX, lyap: np.ndarray) -> ca.MX:
    """s_i = b^T P_i e_i with b = [0, 1] (eqs. 24-28): the row P_i[1, :] applied to e_i."""
    return ca.DM(lyap[:, 1, 0]) * e_pos + ca.DM(lyap[:, 1, 1]) * e_vel


def control_law(ell: ca.MX, fhat: ca.MX, ghat: ca.MX, a_lr: ca.MX, phi: ca.MX) -> ca.MX:
    """tau_i = (ell_i - fhat_i - a_LR_i phi_i) / ghat_i (eq. 15)."""
    return (ell - fhat - a_lr * phi) / ghat


def projection(value: ca.MX, raw: ca.MX, lower: float, upper: float, eps_theta: float) -> ca.MX:
    """Smooth component-wise projection onto [lower, upper] (eqs. 24-27, spec Section 4).

    Where a component is past its bound by dist and its raw derivative points further out,
    the derivative is scaled by 1 - min(1, dist / eps_theta); it is 0 from dist = eps_theta
    on, so the component stays within eps_theta of the box.
    """
    # Written around the box's middle so that each component costs a dozen vector passes:
    # dist = |value - mid| - half (negative inside), "further out" = raw (value - mid) > 0.
    mid, half = (upper + lower) / 2.0, (upper - lower) / 2.0
    offset = value - mid
    past = ca.fmin(1, ca.fmax(0, ca.fabs(offset) - half) * (1.0 / eps_theta))
    return raw - raw * (past * (raw * offset > 0))  # (no vector of ones to fill)


def dead_zone(s: ca.MX, d0: float) -> ca.MX:
    """The dead zone's switch (eqs. 24, 26): 0 where s_i^2 <= d0_i^2, else 1.

    The adaptation law multiplies its scalar gains by it, so that inside the dead zone both
    derivatives of joint i are exactly 0 at no cost per rule."""
    return ca.if_else(s**2 > d0**2, 1, 0)


def dead_zone_gates(terms: ControllerTerms, ad: Adaptation, n: int) -> list[ca.MX]:
    """`dead_zone` of each joint's s_i (eqs. 24, 26): the factor of both adaptation
    derivatives of joint i, so where it is 0 joint i's theta and vartheta stand still."""
    return [dead_zone(terms.s[i], ad.d0[i]) for i in range(n)]


def box_distance(value: ca.MX, lower: float, upper: float) -> ca.MX:
    """Largest distance of any component of value outside [lower, upper] (0 inside).

    As max(0, max(value) - upper, lower - min(value)): rounding is monotone, so this is
    exactly the largest component-wise distance, for two reductions and no vector pass."""
    return ca.fmax(0, ca.fmax(ca.mmax(value) - upper, lower - ca.mmin(value)))


def disturbance(qd: ca.MX, t: ca.MX, dist: Disturbance, n: int) -> ca.MX:
    """Delta_i = sum_j G_ij sin(qd_j) + A_i sin(w t) (eq. 32), zero when disabled."""
    if not dist.enabled:
        return ca.MX.zeros(n, 1)
    gain = ca.DM(np.array(dist.velocity_gain, dtype=float))
    return ca.mtimes(gain, ca.sin(qd)) + ca.DM(list(dist.time_amplitude)) * ca.sin(
        dist.time_frequency * t
    )


@dataclass(frozen=True)
class ControllerTerms:
    """Intermediate expressions of one controller evaluation, shared by the control law and
    the adaptation law (each an MX column of n entries unless noted)."""

    mu: list[ca.MX]  # per joint, the N firing strengths it uses
    mu_prime: list[ca.MX]  # per joint, [mu; 1] (N+1)
    beta: list[ca.MX]  # per joint, its slice of theta (N)
    omega: list[ca.MX]  # per joint, its slice of theta (N+1)
    phi: ca.MX
    s: ca.MX
    varphi: ca.MX
    ell: ca.MX
    fhat: ca.MX
    ghat: ca.MX
    tau: ca.MX


@dataclass(frozen=True)
class _Layout:
    n: int
    rules: int

    @property
    def n_theta(self) -> int:
        return 2 * self.rules + 1

    def beta(self, theta: ca.MX, i: int) -> ca.MX:
        start = i * self.n_theta
        return theta[start : start + self.rules]

    def omega(self, theta: ca.MX, i: int) -> ca.MX:
        start = i * self.n_theta + self.rules
        return theta[start : start + self.rules + 1]


def controller_terms(
    xbar: ca.MX,
    qm: ca.MX,
    qdm: ca.MX,
    theta: ca.MX,
    vartheta: ca.MX,
    t: ca.MX,
    config: RMFCConfig,
    base: RuleBase,
    lyap: np.ndarray,
    *,
    fused_sums: bool = False,
) -> ControllerTerms:
    """Firing strengths, phi, s, varphi, ell, fhat, ghat and tau (eqs. 13-15, spec Section 3).

    fused_sums: the rule sums (fhat, ghat, phi) as one `ordered_sums` pass instead of one
    dot / 1-norm each: the same bits and ~1 us faster per compiled rhs, but in CasADi's VM,
    which interprets the kernel's SX instructions one by one, a simulation takes twice as
    long; so the closed loop uses it only for generated C (`ClosedLoop.rhs_codegen`)."""
    n = config.n
    lay = _Layout(n, base.rules())
    qbar, qdbar = xbar[:n], xbar[n:]
    mu = firing_strengths(xbar, config.labels, base)
    rules = lay.rules
    beta = [lay.beta(theta, i) for i in range(n)]
    omega = [lay.omega(theta, i) for i in range(n)]
    # fhat_i = beta_i . mu, ghat_i = omega_i[:N] . mu + omega_i[N] (= omega_i . [mu; 1]
    # without forming [mu; 1]: the same sum in the same order, entry N times 1 exact), and
    # phi (a 1-norm per distinct mu): 3n sums over N (2n + 1 for the grid's shared mu).
    pairs = [(beta[i], mu[i]) for i in range(n)] + [(omega[i][:rules], mu[i]) for i in range(n)]
    summands = _shared([phi_summands(m) for m in mu], mu)
    first = [next(j for j in range(i + 1) if summands[j] is summands[i]) for i in range(n)]
    distinct = sorted(set(first))
    pairs += [(summands[j], None) for j in distinct]
    sums = ordered_sums(pairs, rules) if fused_sums else [_sum(x, y) for x, y in pairs]
    fhat = ca.vertcat(*sums[:n])
    ghat = ca.vertcat(*[sums[n + i] + omega[i][rules] for i in range(n)])
    phi = ca.vertcat(*[sums[2 * n + distinct.index(first[i])] for i in range(n)])
    s = sliding_variable(qbar - qm, qdbar - qdm, lyap)
    varphi = ca.tanh(s * phi / config.adaptation.eps)
    ell = synthesis_input(qbar, qdbar, t, config.reference)
    mu_prime = _shared([ca.vertcat(m, 1) for m in mu], mu)  # (kept for ControllerTerms)
    a_lr = varphi * vartheta
    tau = control_law(ell, fhat, ghat, a_lr, phi)
    return ControllerTerms(mu, mu_prime, beta, omega, phi, s, varphi, ell, fhat, ghat, tau)


# Entries per call of `ordered_sums`'s kernel (the kernel's C grows with it, not with N).
# Paper arm's compiled rhs in the dead zone (gcc -O2 -march=native, CPU time): five separate
# sums 4.1 us; fused, k = 5: 4.2 us (call overhead), 25: 2.9 us, 125: 3.8 us (too long a
# straight line for the CPU to overlap the chains).
SUM_CHUNK = 25


def _sum(x: ca.MX, y: ca.MX | None) -> ca.MX:
    """x . y, or the 1-norm of x where y is None (each summed from entry 0 up)."""
    return ca.norm_1(x) if y is None else ca.dot(x, y)


def ordered_sums(terms: list[tuple[ca.MX, ca.MX | None]], length: int) -> list[ca.MX]:
    """`_sum(x, y)` for each (x, y) of `terms` (vectors of `length` entries), each summed from
    entry 0 up with the accumulator starting at 0, exactly as casadi_dot / casadi_norm_1 do
    (so the same bits), but in one pass: an SX kernel on chunks of k = SUM_CHUNK entries
    (straight-line code with the sums' dependency chains side by side, for the CPU to
    overlap) folded over the chunks with mapaccum, then one on the remaining entries.
    Separate sums run their chains of N dependent adds one after another."""
    vectors: list[ca.MX] = []
    for pair in terms:
        for v in pair:
            if v is not None and all(v is not u for u in vectors):
                vectors.append(v)
    k = min(SUM_CHUNK, length)
    count, rest = divmod(length, k)
    acc = ca.MX.zeros(len(terms))
    if count:
        kernel = _sums_kernel(terms, vectors, k)
        fold = kernel.mapaccum("sums", count) if count > 1 else kernel
        out = fold(acc, *[ca.reshape(v[: count * k], k, count) for v in vectors])
        acc = out[:, -1] if count > 1 else out
    if rest:
        acc = _sums_kernel(terms, vectors, rest)(acc, *[v[count * k :] for v in vectors])
    return [acc[p] for p in range(len(terms))]


def _sums_kernel(
    terms: list[tuple[ca.MX, ca.MX | None]], vectors: list[ca.MX], k: int
) -> ca.Function:
    """(acc, chunk of each vector) -> acc advanced over the chunk's k entries, in order."""
    acc = ca.SX.sym("acc", len(terms))
    syms = [ca.SX.sym(f"v{j}", k) for j in range(len(vectors))]

    def sym(v: ca.MX) -> ca.SX:  # by identity: MX == builds an expression
        return syms[next(j for j, u in enumerate(vectors) if u is v)]

    out = []
    for p, (x, y) in enumerate(terms):
        sx, sy = sym(x), None if y is None else sym(y)
        a = acc[p]
        for j in range(k):
            a = a + (ca.fabs(sx[j]) if sy is None else sx[j] * sy[j])
        out.append(a)
    return ca.Function(f"sums_chunk{k}", [acc] + syms, [ca.vertcat(*out)])


def _shared(values: list[ca.MX], keys: list[ca.MX]) -> list[ca.MX]:
    """values[i], but one expression for joints whose keys are the same expression (the
    grid's shared mu), so that [mu; 1] is built once."""
    out: list[ca.MX] = []
    for i, key in enumerate(keys):
        same = next((j for j in range(i) if keys[j] is key), None)
        out.append(values[i] if same is None else out[same])
    return out


def parameter_derivative(
    v: ca.MX, v0: ca.MX, m: ca.MX, a: ca.MX, b: ca.MX, lower: float, upper: float, eps: float
) -> ca.MX:
    """proj(m a - b (v - v0)) (eqs. 24-27): raw_beta_i / raw_omega_i of `adaptation_law`
    with the scalar gains hoisted (beta: m = mu, a = gate s_i / r_beta_i,
    b = gate sigma1 / r_beta_i; omega: m = [mu; 1], a = gate tau_i s_i / r_omega_i,
    b = gate sigma1 / r_omega_i), then the projection onto [lower, upper]."""
    return projection(v, m * a - b * (v - v0), lower, upper, eps)


class _GatedRules:
    """The N-vector `parameter_derivative` behind a short-circuiting switch on the dead
    zone's gate: inside the dead zone the derivative is exactly 0 (`dead_zone`), so the
    ~15 vector passes over N are skipped (a fill with zeros instead), in the VM and in the
    generated C (an `if` around two calls; inputs are passed as pointers, not copied).
    The active branch is the same MX vector passes as before, so the same bits. (An SX
    kernel mapped over chunks of k rules, as export.embedded_step uses, was no faster in
    the compiled rhs: 8.5 us (k = 5) and 8.4 us (k = 25) against 8.6 us per rhs with both
    joints active, gcc -O2 -march=native: the MX passes vectorise; and the VM would call
    it N/k times.) One switch per parameter box, built on first use."""

    def __init__(self, rules: int, eps: float):
        self.rules, self.eps = rules, eps
        self._switch: dict[tuple[float, float], ca.Function] = {}

    def _make(self, box: tuple[float, float]) -> ca.Function:
        j = len(self._switch)
        v, v0, m = (ca.MX.sym(name, self.rules) for name in ("v", "v0", "m"))
        a, b = ca.MX.sym("a"), ca.MX.sym("b")
        dot = parameter_derivative(v, v0, m, a, b, box[0], box[1], self.eps)
        update = ca.Function(f"rules_dot{j}", [v, v0, m, a, b], [dot])
        still = ca.Function(f"rules_still{j}", [v, v0, m, a, b], [ca.MX.zeros(self.rules)])
        return ca.Function.if_else(f"rules_block{j}", update, still)

    def __call__(
        self,
        gate: ca.MX,
        v: ca.MX,
        v0: ca.MX,
        m: ca.MX,
        a: ca.MX,
        b: ca.MX,
        box: tuple[float, float],
    ) -> ca.MX:
        """proj(m a - b (v - v0)) where gate is 1, else 0 (v, v0, m: N-vectors)."""
        if box not in self._switch:
            self._switch[box] = self._make(box)
        return self._switch[box](gate, v, v0, m, a, b)


def adaptation_law(
    terms: ControllerTerms,
    vartheta: ca.MX,
    theta0: ca.MX,
    tau: ca.MX,
    ad: Adaptation,
    n: int,
    rules: int,
) -> tuple[ca.MX, ca.MX]:
    """(theta_dot, vartheta_dot) of eqs. 24-28 with spec Section 4's reading:
    raw_theta_i = R_i^-1 (w_i s_i - sigma1 (theta_i - theta0_i)), w_i = [mu; mu' tau_i],
    raw_vartheta_i = (phi varphi_i s_i - sigma2 (vartheta_i - vartheta0_i)) / r_vartheta_i,
    then the projection onto the box and the dead zone. theta is the one `terms` was built
    from (its slices terms.beta, terms.omega)."""
    lay = _Layout(n, rules)
    kernels = _GatedRules(rules, ad.eps_theta)
    gates = dead_zone_gates(terms, ad, n)
    theta_dot, vartheta_dot = [], []
    for i in range(n):
        s_i, tau_i, mu = terms.s[i], tau[i], terms.mu[i]
        beta, omega = terms.beta[i], terms.omega[i]
        beta0, omega0 = lay.beta(theta0, i), lay.omega(theta0, i)
        # Scalar gains first (dead zone and R_i^-1 folded in), then the vector passes of
        # beta and omega's rule entries behind the gate's switch; omega's last entry (the
        # always-firing rule, m = 1, times 1 exact) and vartheta as scalars.
        gate = gates[i]
        a_beta, b_beta = gate * s_i / ad.r_beta[i], gate * ad.sigma1 / ad.r_beta[i]
        a_omega = gate * tau_i * s_i / ad.r_omega[i]
        b_omega = gate * ad.sigma1 / ad.r_omega[i]
        beta_box = (-ad.beta_max[i], ad.beta_max[i])
        omega_box = (ad.omega_min[i], ad.omega_max[i])
        theta_dot.append(kernels(gate, beta, beta0, mu, a_beta, b_beta, beta_box))
        theta_dot.append(
            kernels(gate, omega[:rules], omega0[:rules], mu, a_omega, b_omega, omega_box)
        )
        theta_dot.append(
            parameter_derivative(
                omega[rules], omega0[rules], 1.0, a_omega, b_omega, *omega_box, ad.eps_theta
            )
        )
        raw_vartheta = (
            gate
            * (terms.phi[i] * terms.varphi[i] * s_i - ad.sigma2 * (vartheta[i] - ad.vartheta0[i]))
            / ad.r_vartheta[i]
        )
        vartheta_dot.append(
            projection(
                vartheta[i], raw_vartheta, -ad.vartheta_max[i], ad.vartheta_max[i], ad.eps_theta
            )
        )
    return ca.vertcat(*theta_dot), ca.vertcat(*vartheta_dot)


def box_violation(theta: ca.MX, vartheta: ca.MX, ad: Adaptation, n: int, rules: int) -> ca.MX:
    """Largest distance of any adaptive parameter outside its box M_theta x M_vartheta."""
    lay = _Layout(n, rules)
    parts = []
    for i in range(n):
        parts.append(box_distance(lay.beta(theta, i), -ad.beta_max[i], ad.beta_max[i]))
        parts.append(box_distance(lay.omega(theta, i), ad.omega_min[i], ad.omega_max[i]))
        parts.append(box_distance(vartheta[i], -ad.vartheta_max[i], ad.vartheta_max[i]))
    return ca.mmax(ca.vertcat(*parts))


# --- assembled Functions -------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Controller:
    """The RMFC's Functions for one configuration (see TEAM.md "build API as built").

    firing(xbar) -> (mu [N x n], phi [n]); control(xbar, qM, qdM, theta, vartheta, t) -> tau;
    adaptation(xbar, qM, qdM, theta, vartheta, t, tau, theta0) -> (theta_dot, vartheta_dot);
    reference(qM, qdM, t) -> (qdM_dot, qddM); ghat(xbar, theta) -> ghat.
    """

    config: RMFCConfig
    n: int
    rules: int
    n_theta: int
    rule_base: RuleBase
    P: np.ndarray
    firing: ca.Function
    control: ca.Function
    adaptation: ca.Function
    reference: ca.Function
    ghat: ca.Function


def build_controller(config: RMFCConfig) -> Controller:
    """Controller, adaptation and reference-model Functions of `config` (eqs. 3, 13-15, 24-28).

    Raises ConfigError (from validate_config) naming a field out of its bounds."""
    validate_config(config)
    n = config.n
    base = rule_base(config)
    rules = base.rules()
    n_theta = 2 * rules + 1
    lyap = lyapunov_matrices(config)

    xbar = ca.MX.sym("xbar", 2 * n)
    qm, qdm = ca.MX.sym("qM", n), ca.MX.sym("qdM", n)
    theta = ca.MX.sym("theta", n * n_theta)
    theta0 = ca.MX.sym("theta0", n * n_theta)
    vartheta = ca.MX.sym("vartheta", n)
    t = ca.MX.sym("t")
    tau_in = ca.MX.sym("tau", n)

    terms = controller_terms(xbar, qm, qdm, theta, vartheta, t, config, base, lyap)
    firing = ca.Function(
        "firing", [xbar], [ca.horzcat(*terms.mu), terms.phi], ["xbar"], ["mu", "phi"]
    )
    control = ca.Function(
        "control",
        [xbar, qm, qdm, theta, vartheta, t],
        [terms.tau],
        ["xbar", "qM", "qdM", "theta", "vartheta", "t"],
        ["tau"],
    )
    theta_dot, vartheta_dot = adaptation_law(
        terms, vartheta, theta0, tau_in, config.adaptation, n, rules
    )
    adaptation = ca.Function(
        "adaptation",
        [xbar, qm, qdm, theta, vartheta, t, tau_in, theta0],
        [theta_dot, vartheta_dot],
        ["xbar", "qM", "qdM", "theta", "vartheta", "t", "tau", "theta0"],
        ["theta_dot", "vartheta_dot"],
    )
    reference = ca.Function(
        "reference",
        [qm, qdm, t],
        list(reference_model(qm, qdm, t, config.reference)),
        ["qM", "qdM", "t"],
        ["qdM_dot", "qddM"],
    )
    ghat = ca.Function("ghat", [xbar, theta], [terms.ghat], ["xbar", "theta"], ["ghat"])
    return Controller(
        config, n, rules, n_theta, base, lyap, firing, control, adaptation, reference, ghat
    )


def as_plant(plant: object) -> PlantFn:
    """Normalise a plant to (q, qd, tau, t) -> qdd: a derive.Dynamics (its `forward`
    Function (q, qd, tau) -> qdd), a CasADi Function with 3 or 4 inputs, or a callable."""
    forward = getattr(plant, "forward", None)
    if isinstance(forward, ca.Function):
        return lambda q, qd, tau, t: forward(q, qd, tau)
    if isinstance(plant, ca.Function):
        if plant.n_in() == 3:
            return lambda q, qd, tau, t: plant(q, qd, tau)
        if plant.n_in() == 4:
            return lambda q, qd, tau, t: plant(q, qd, tau, t)
        raise ValueError(f"plant: a CasADi Function needs 3 or 4 inputs, has {plant.n_in()}")
    if callable(plant):
        return plant  # type: ignore[return-value]
    raise TypeError(f"plant: expected Dynamics, casadi.Function or callable, got {type(plant)}")


@dataclass(frozen=True, eq=False)
class ClosedLoop:
    """Closed loop of plant + RMFC: rhs(x, t, noise, p) -> xdot and
    outputs(x, t, noise, p) -> [tau (n); ghat (n); box_violation (1)], with p = theta0;
    box_violation(x) -> scalar. The slices index x. rhs_codegen / outputs_codegen: the same
    Functions (same bits) formulated for generated C, fast there but slow in the VM."""

    controller: Controller
    config: RMFCConfig
    n_x: int
    n_p: int
    rhs: ca.Function
    outputs: ca.Function
    box_violation: ca.Function
    q: slice
    qd: slice
    qM: slice
    qdM: slice
    theta: slice
    vartheta: slice
    # rhs and outputs again, formulated for generated C (`controller_terms(fused_sums=True)`):
    # same inputs, outputs and bits; rmfc_codegen.generate uses them where present.
    rhs_codegen: ca.Function | None = None
    outputs_codegen: ca.Function | None = None
    # gates(x, t, noise, p) -> the dead zone's switch of each joint (`dead_zone_gates`), and
    # per gate the (start, stop) of x whose derivative is exactly 0 when it is 0 (joint i's
    # theta): the generated driver skips RK4's passes over a span its gate keeps still.
    gates: ca.Function | None = None
    gated: tuple[tuple[int, int], ...] = ()
    # rhs_still(x, t, noise, p) -> the entries of xdot outside the gated spans, in order:
    # all the driver needs while every gate is 0 (the spans' derivatives are 0 then), for
    # none of the adaptation's vector passes.
    rhs_still: ca.Function | None = None


def build_closed_loop(config: RMFCConfig, plant: object) -> ClosedLoop:
    """rhs and outputs of the closed loop (spec Sections 1-4): the plant (real parameters)
    driven by tau + Delta, the controller fed qbar = q + n_p, qdbar = qd + n_v, the
    reference model, and the adaptation law. `plant` as in `as_plant`."""
    controller = build_controller(config)
    accel = as_plant(plant)
    n, n_theta = config.n, controller.n_theta
    joints = getattr(plant, "n", None)
    if isinstance(plant, ca.Function):
        joints = plant.size1_in(0)
    if isinstance(joints, int) and joints != n:
        raise ValueError(f"plant has {joints} joints: the configuration has n = {n}")
    sl = _state_slices(n, n_theta)
    n_x = sl["vartheta"].stop
    # Twice: for CasADi's VM (separate sums) and for generated C (fused sums), same bits.
    start = sl["theta"].start
    gated = tuple((start + i * n_theta, start + (i + 1) * n_theta) for i in range(n))
    (rhs, outputs, bv_fn, _, _), (rhs_c, outputs_c, _, gates, still) = (
        _loop_functions(config, controller, accel, sl, fused, gated) for fused in (False, True)
    )
    return ClosedLoop(
        controller=controller,
        config=config,
        n_x=n_x,
        n_p=n * n_theta,
        rhs=rhs,
        outputs=outputs,
        box_violation=bv_fn,
        **sl,
        rhs_codegen=rhs_c,
        outputs_codegen=outputs_c,
        gates=gates,
        gated=gated,
        rhs_still=still,
    )


def _loop_functions(
    config: RMFCConfig,
    controller: Controller,
    accel: PlantFn,
    sl: dict[str, slice],
    fused: bool,
    gated: tuple[tuple[int, int], ...],
) -> tuple[ca.Function, ca.Function, ca.Function, ca.Function | None, ca.Function | None]:
    """(rhs, outputs, box_violation, gates, rhs_still) of the closed loop, the rule sums
    fused or not; rhs_still keeps the entries of xdot outside the `gated` spans. gates and
    rhs_still are for generated C only: None unless fused."""
    n, rules, n_theta = config.n, controller.rules, controller.n_theta
    x = ca.MX.sym("x", sl["vartheta"].stop)
    t = ca.MX.sym("t")
    noise = ca.MX.sym("noise", 2 * n)
    theta0 = ca.MX.sym("p", n * n_theta)
    q, qd, qm, qdm = (x[sl[k]] for k in ("q", "qd", "qM", "qdM"))
    theta, vartheta = x[sl["theta"]], x[sl["vartheta"]]
    xbar = ca.vertcat(q, qd) + noise

    terms = controller_terms(
        xbar,
        qm,
        qdm,
        theta,
        vartheta,
        t,
        config,
        controller.rule_base,
        controller.P,
        fused_sums=fused,
    )
    theta_dot, vartheta_dot = adaptation_law(
        terms, vartheta, theta0, terms.tau, config.adaptation, n, rules
    )
    qdd = accel(q, qd, terms.tau + disturbance(qd, t, config.disturbance, n), t)
    _, qddm = reference_model(qm, qdm, t, config.reference)
    xdot = ca.vertcat(qd, qdd, qdm, qddm, theta_dot, vartheta_dot)
    names_in = ["x", "t", "noise", "p"]
    rhs = ca.Function("rhs", [x, t, noise, theta0], [xdot], names_in, ["xdot"])
    bv = box_violation(theta, vartheta, config.adaptation, n, rules)
    outputs = ca.Function(
        "outputs", [x, t, noise, theta0], [ca.vertcat(terms.tau, terms.ghat, bv)], names_in, ["y"]
    )
    bv_fn = ca.Function("box_violation", [x], [bv], ["x"], ["box_violation"])
    if not fused:
        return rhs, outputs, bv_fn, None, None
    gate = ca.vertcat(*dead_zone_gates(terms, config.adaptation, n))
    gates = ca.Function("gates", [x, t, noise, theta0], [gate], names_in, ["gate"])
    # From the pieces, not by indexing xdot: a selection from the whole vertcat would keep
    # every node of theta_dot (CasADi does not prune through a concatenation).
    th = sl["theta"]
    if gated[0][0] != th.start or gated[-1][1] != th.stop:
        raise ValueError(f"gated spans {gated} must tile theta {th}")
    still = ca.Function(
        "rhs_still", [x, t, noise, theta0], [ca.vertcat(qd, qdd, qdm, qddm, vartheta_dot)],
        names_in, ["xdot_rest"],
    )
    return rhs, outputs, bv_fn, gates, still


def _state_slices(n: int, n_theta: int) -> dict[str, slice]:
    theta_stop = 4 * n + n * n_theta
    return {
        "q": slice(0, n),
        "qd": slice(n, 2 * n),
        "qM": slice(2 * n, 3 * n),
        "qdM": slice(3 * n, 4 * n),
        "theta": slice(4 * n, theta_stop),
        "vartheta": slice(theta_stop, theta_stop + n),
    }


def initial_state(
    closed_loop: ClosedLoop,
    theta0: np.ndarray,
    vartheta0: np.ndarray | None = None,
    *,
    q0: np.ndarray | None = None,
    qd0: np.ndarray | None = None,
) -> np.ndarray:
    """x(0): plant and reference model at the reference's (q0, qd0) (spec Section 2) unless
    q0 / qd0 are given for the plant, theta = theta0, vartheta = vartheta0 (default: the
    config's vartheta0)."""
    config = closed_loop.controller.config
    n = config.n
    theta0 = np.asarray(theta0, dtype=float).ravel()
    if theta0.size != closed_loop.n_p:
        raise ValueError(f"theta0 has {theta0.size} entries: needs n(2N+1) = {closed_loop.n_p}")
    if vartheta0 is None:
        vartheta0 = np.array(config.adaptation.vartheta0, dtype=float)
    vartheta0 = np.asarray(vartheta0, dtype=float).ravel()
    if vartheta0.size != n:
        raise ValueError(f"vartheta0 has {vartheta0.size} entries: needs n = {n}")
    qm0 = np.array(config.reference.q0, dtype=float)
    qdm0 = np.array(config.reference.qd0, dtype=float)
    q0 = qm0 if q0 is None else np.asarray(q0, dtype=float).ravel()
    qd0 = qdm0 if qd0 is None else np.asarray(qd0, dtype=float).ravel()
    x0 = np.concatenate([q0, qd0, qm0, qdm0, theta0, vartheta0])
    if x0.size != closed_loop.n_x:
        raise ValueError(f"initial state has {x0.size} entries: needs n_x = {closed_loop.n_x}")
    if not np.all(np.isfinite(x0)):
        raise ValueError("initial state: theta0, vartheta0, q0 and qd0 must be finite")
    return x0
