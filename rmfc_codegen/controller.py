"""The RMFC's expressions for one evaluation, on CasADi MX: the controller terms (firing
strengths, fhat, ghat, phi, s, varphi, ell and tau; eqs. 13-15, spec Section 3) and the
adaptation law over the rules (eqs. 24-28, spec Section 4), with the box violation.

Owns the rule-level assembly: which slice of theta each joint's beta_i and omega_i are
(`ThetaLayout`, joint-major theta = [beta_1 (N); omega_1 (N+1); beta_2; ...]), how the rule
sums are formed (`rmfc_codegen.rule_sums`) and the dead zone's short-circuiting switch
around each joint's vector passes (`GatedRules`). The equations themselves are the pure
functions of `rmfc_codegen.laws`; `rmfc_codegen.build` turns these expressions into the
controller's and the closed loop's Functions.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from rmfc_codegen.config import Adaptation, RMFCConfig
from rmfc_codegen.fuzzy import RuleBase, firing_strengths, phi_summands
from rmfc_codegen.laws import (
    adaptation_gains,
    box_distance,
    control_law,
    dead_zone,
    parameter_boxes,
    parameter_derivative,
    projection,
    sliding_variable,
    synthesis_input,
    vartheta_rate_raw,
)
from rmfc_codegen.rule_sums import ordered_sums, rule_sum, shared_by_key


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
class ThetaLayout:
    """Where joint i's beta_i (N) and omega_i (N+1) sit in a joint-major theta (or theta0)."""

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


@dataclass(frozen=True)
class RuleBlock:
    """Joint i's rule-level adaptation as the generated driver runs it in C (eqs. 24-27):
    theta_dot of beta_i (N entries, m = mu_i) and omega_i (N + 1, m = [mu_i; 1]) is
    `laws.parameter_derivative` entry by entry, with the scalar gains of `rhs_sums`.

    theta_start: x index of beta_i[0] (omega_i follows at + rules); p_start: the same in
    p = theta0; mu_start: where the driver keeps mu_i (the distinct firing-strength vectors,
    stacked). The three boxes are those of `box_violation`, which the driver evaluates in C
    from them."""

    joint: int
    theta_start: int
    p_start: int
    rules: int
    mu_start: int
    beta_box: tuple[float, float]
    omega_box: tuple[float, float]
    eps_theta: float
    vartheta_box: tuple[float, float] = (-np.inf, np.inf)  # joint i's M_vartheta
    # (offset, count) in `rule_memberships`' output of the membership vector of each input
    # joint i reads, first input slowest (`fuzzy.firing_strengths`' order)
    memberships: tuple[tuple[int, int], ...] = ()


def distinct_firing(mu: list[ca.MX]) -> tuple[list[ca.MX], list[int]]:
    """(the distinct firing-strength vectors, by identity; for each joint the index of its
    own among them): the grid's one shared mu, or one per joint."""
    distinct: list[ca.MX] = []
    index = []
    for m in mu:
        j = next((k for k, u in enumerate(distinct) if u is m), None)
        if j is None:
            distinct.append(m)
            j = len(distinct) - 1
        index.append(j)
    return distinct, index


def dead_zone_gates(terms: ControllerTerms, ad: Adaptation, n: int) -> list[ca.MX]:
    """`dead_zone` of each joint's s_i (eqs. 24, 26): the factor of both adaptation
    derivatives of joint i, so where it is 0 joint i's theta and vartheta stand still."""
    return [dead_zone(terms.s[i], ad.d0[i]) for i in range(n)]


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
    sums: ca.MX | None = None,
) -> ControllerTerms:
    """Firing strengths, phi, s, varphi, ell, fhat, ghat and tau (eqs. 13-15, spec Section 3).

    fused_sums: the rule sums (fhat, ghat, phi) as one `ordered_sums` pass instead of one
    dot / 1-norm each: the same bits and ~1 us faster per compiled rhs, but in CasADi's VM,
    which interprets the kernel's SX instructions one by one, a simulation takes twice as
    long; so the closed loop uses it only for generated C (`ClosedLoop.rhs_codegen`).
    sums: the rule sums given instead, a 3n-vector [beta_i . mu_i (n); omega_i[:N] . mu_i
    (n); phi_i (n)] (`RULE_SUMS` layout; the generated driver forms them in C, `rhs_sums`)."""
    n = config.n
    lay = ThetaLayout(n, base.rules())
    qbar, qdbar = xbar[:n], xbar[n:]
    mu = firing_strengths(xbar, config.labels, base)
    rules = lay.rules
    beta = [lay.beta(theta, i) for i in range(n)]
    omega = [lay.omega(theta, i) for i in range(n)]
    # fhat_i = beta_i . mu, ghat_i = omega_i[:N] . mu + omega_i[N] (= omega_i . [mu; 1]
    # without forming [mu; 1]: the same sum in the same order, entry N times 1 exact), and
    # phi (a 1-norm per distinct mu): 3n sums over N (2n + 1 for the grid's shared mu).
    pairs = [(beta[i], mu[i]) for i in range(n)] + [(omega[i][:rules], mu[i]) for i in range(n)]
    summands = shared_by_key([phi_summands(m) for m in mu], mu)
    first = [next(j for j in range(i + 1) if summands[j] is summands[i]) for i in range(n)]
    distinct = sorted(set(first))
    pairs += [(summands[j], None) for j in distinct]
    if sums is not None:
        fhat = sums[:n]
        ghat = sums[n : 2 * n] + ca.vertcat(*[omega[i][rules] for i in range(n)])
        phi = sums[2 * n : 3 * n]
    else:
        got = ordered_sums(pairs, rules) if fused_sums else [rule_sum(x, y) for x, y in pairs]
        fhat = ca.vertcat(*got[:n])
        ghat = ca.vertcat(*[got[n + i] + omega[i][rules] for i in range(n)])
        phi = ca.vertcat(*[got[2 * n + distinct.index(first[i])] for i in range(n)])
    s = sliding_variable(qbar - qm, qdbar - qdm, lyap)
    varphi = ca.tanh(s * phi / config.adaptation.eps)
    ell = synthesis_input(qbar, qdbar, t, config.reference)
    mu_prime = shared_by_key([ca.vertcat(m, 1) for m in mu], mu)  # (kept for ControllerTerms)
    a_lr = varphi * vartheta
    tau = control_law(ell, fhat, ghat, a_lr, phi)
    return ControllerTerms(mu, mu_prime, beta, omega, phi, s, varphi, ell, fhat, ghat, tau)


class GatedRules:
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
    lay = ThetaLayout(n, rules)
    kernels = GatedRules(rules, ad.eps_theta)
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
        a_beta, b_beta, a_omega, b_omega = adaptation_gains(gate, s_i, tau_i, ad, i)
        beta_box, omega_box = parameter_boxes(ad, i)
        theta_dot.append(kernels(gate, beta, beta0, mu, a_beta, b_beta, beta_box))
        theta_dot.append(
            kernels(gate, omega[:rules], omega0[:rules], mu, a_omega, b_omega, omega_box)
        )
        theta_dot.append(
            parameter_derivative(
                omega[rules], omega0[rules], 1.0, a_omega, b_omega, *omega_box, ad.eps_theta
            )
        )
        raw_vartheta = vartheta_rate_raw(
            gate, terms.phi[i], terms.varphi[i], s_i, vartheta[i], ad.vartheta0[i], ad.sigma2,
            ad.r_vartheta[i], ad.vartheta_leak,
        )
        vartheta_dot.append(
            projection(
                vartheta[i], raw_vartheta, -ad.vartheta_max[i], ad.vartheta_max[i], ad.eps_theta
            )
        )
    return ca.vertcat(*theta_dot), ca.vertcat(*vartheta_dot)


def box_violation(theta: ca.MX, vartheta: ca.MX, ad: Adaptation, n: int, rules: int) -> ca.MX:
    """Largest distance of any adaptive parameter outside its box M_theta x M_vartheta."""
    lay = ThetaLayout(n, rules)
    parts = []
    for i in range(n):
        beta_box, omega_box = parameter_boxes(ad, i)
        parts.append(box_distance(lay.beta(theta, i), *beta_box))
        parts.append(box_distance(lay.omega(theta, i), *omega_box))
        parts.append(box_distance(vartheta[i], -ad.vartheta_max[i], ad.vartheta_max[i]))
    return ca.mmax(ca.vertcat(*parts))
