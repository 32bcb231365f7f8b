"""The fuzzy layer of the RMFC: membership functions, rule bases, firing strengths and the
alpha-cut centroid of the credited consequents (paper eqs. 4-13; spec Section 3).

The rule layer is built as vectorised CasADi MX expressions: the firing strengths of a rule
grid are the Kronecker product of the per-input membership vectors (outer products and a
reshape), so generated C is a few loops over N instead of N unrolled products
(`../shared/codegen-facts.md`: 17 kB of C instead of 821 kB at n = 2).

A rule base is data (`RuleBase`): for each joint, the inputs its rules read; its rules are the
full grid over those inputs' labels, numbered with the first input read varying slowest
(`RuleBase.label_table`). `firing_function` / `firing_values` evaluate the same firing
strengths as numbers (for the initial parameters and design code: the one implementation the
controller uses, never the NumPy reference). The NumPy functions at the end (eqs. 6, 12, 13)
describe the consequent side of one rule; the controller of `build.py` never evaluates them,
it uses their closed-form result (eq. 15), and the tests check that the two agree.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import casadi as ca
import numpy as np

from rmfc_codegen.config import Labels, RMFCConfig


@dataclass(frozen=True)
class RuleBase:
    """Which controller inputs each joint's rules read (spec Section 3).

    `inputs[i]` lists the indices into xbar = [qbar_1..qbar_n, qdbar_1..qdbar_n] that joint
    i's rules read; the rules are every combination of one label per read input.
    `label_counts[k]` is the number K_k of labels of input k. `shared` is True when every joint
    reads the same inputs (the paper's grid), so the firing strengths are computed once.
    """

    kind: str
    inputs: tuple[tuple[int, ...], ...]
    label_counts: tuple[int, ...]

    @property
    def n(self) -> int:
        return len(self.inputs)

    @property
    def shared(self) -> bool:
        return all(inp == self.inputs[0] for inp in self.inputs)

    def rules(self, joint: int = 0) -> int:
        """N_i, the number of rules of joint i (without the always-firing rule N+1)."""
        return int(np.prod([self.label_counts[k] for k in self.inputs[joint]]))

    def label_table(self, joint: int = 0) -> np.ndarray:
        """(N_i x len(inputs[joint])) integer table: row j = the label index rule j picks for
        each input it reads, in the order of `firing_strengths` (first input slowest)."""
        counts = [self.label_counts[k] for k in self.inputs[joint]]
        grids = np.meshgrid(*[np.arange(c) for c in counts], indexing="ij")
        return np.stack([g.ravel() for g in grids], axis=1)


def rule_base(config: RMFCConfig) -> RuleBase:
    """The rule base of `config.rule_base`: "grid" (every joint reads all 2n inputs,
    N = K^(2n), paper Section III) or "per-joint" (joint i reads (qbar_i, qdbar_i), N = K^2)."""
    n = config.n
    counts = tuple(lab.count for lab in config.labels)
    if config.rule_base == "grid":
        inputs = tuple(tuple(range(2 * n)) for _ in range(n))
    elif config.rule_base == "per-joint":
        inputs = tuple((i, n + i) for i in range(n))
    else:
        raise ValueError(f"rule_base: unknown rule base {config.rule_base!r}")
    return RuleBase(kind=config.rule_base, inputs=inputs, label_counts=counts)


def membership(x: ca.MX, labels: Labels, min_exponent: float | None = None) -> ca.MX:
    """Membership degrees of scalar input x in each of its K labels, a K-vector
    `exp(-(x - m)^2 / a)` (eq. 4). `min_exponent`: the exponent is first raised to at least
    this (fmax), so that exp never underflows (rmfc_codegen.export.step.floored_membership);
    None: eq. 4 as it stands."""
    m = ca.DM(list(labels.centres))
    a = ca.DM(list(labels.widths))
    exponent = -((x - m) ** 2) / a
    if min_exponent is not None:
        exponent = ca.fmax(exponent, min_exponent)
    return ca.exp(exponent)


def kron_vectors(vectors: Sequence[ca.MX]) -> ca.MX:
    """Kronecker product of column vectors, first vector varying slowest.

    Built from outer products: vec(b a^T) (column-major) = kron(a, b). One outer product per
    input, so the expression graph has 2n - 1 nodes whatever N is.
    """
    out = vectors[0]
    for v in vectors[1:]:
        outer = ca.mtimes(v, out.T)  # (len v) x (len out); column-major vec = kron(out, v)
        out = ca.reshape(outer, outer.numel(), 1)
    return out


def firing_strengths(xbar: ca.MX, labels: Sequence[Labels], base: RuleBase) -> list[ca.MX]:
    """Firing strengths mu_j = prod_k A_k^j(xbar_k) of each joint's rules (paper, after
    eq. 7), one N_i-vector per joint. Each input's membership vector is computed once and the
    grid's vector is one shared expression for all joints."""
    memberships = {
        k: membership(xbar[k], labels[k]) for k in sorted({k for inp in base.inputs for k in inp})
    }
    cache: dict[tuple[int, ...], ca.MX] = {}
    out = []
    for inputs in base.inputs:
        if inputs not in cache:
            cache[inputs] = kron_vectors([memberships[k] for k in inputs])
        out.append(cache[inputs])
    return out


def firing_function(config: RMFCConfig) -> ca.Function:
    """`firing_strengths` of `config`'s rule base as a Function xbar (2n) -> (mu_1, .., mu_n),
    mu_i the N_i firing strengths joint i uses (eq. 5), for numbers (`firing_values`)."""
    base = rule_base(config)
    xbar = ca.MX.sym("xbar", 2 * config.n)
    mu = firing_strengths(xbar, config.labels, base)
    names = [f"mu_{i + 1}" for i in range(config.n)]
    return ca.Function("firing_strengths", [xbar], mu, ["xbar"], names)


def firing_values(config: RMFCConfig, points: np.ndarray) -> np.ndarray:
    """The firing strengths of each joint at each point: array (n, K, N) for points (K x 2n),
    by `firing_function` mapped over the points (the controller's own arithmetic). Every
    joint must have the same number N of rules."""
    points = np.asarray(points, dtype=float)
    n = config.n
    if points.ndim != 2 or points.shape[1] != 2 * n or len(points) < 1:
        raise ValueError(f"points must be an array K x 2n = K x {2 * n}, got {points.shape}")
    base = rule_base(config)
    if len({base.rules(i) for i in range(n)}) != 1:
        raise ValueError("firing_values: every joint needs the same number of rules")
    mapped = firing_function(config).map(len(points))
    out = mapped(points.T)
    out = [out] if n == 1 else out
    return np.stack([np.asarray(mu).T for mu in out])


def phi_term(mu: ca.MX) -> ca.MX:
    """phi = sum_j mu_j sqrt(1/mu_j - 1) = sum_j sqrt(mu_j (1 - mu_j)) (mu_LR, after eq. 15).

    The product form avoids dividing by a firing strength that underflows to 0; fmax(0, .)
    guards against mu_j rounding slightly above 1. The terms are >= 0, so their sum is their
    1-norm: one pass over N in generated C, where sum1 fills a row of ones and multiplies.
    """
    return ca.norm_1(phi_summands(mu))


def phi_summands(mu: ca.MX) -> ca.MX:
    """The terms sqrt(mu_j (1 - mu_j)) of `phi_term`, summed there in index order."""
    return ca.sqrt(ca.fmax(0, mu - mu**2))


# --- consequent side of one rule (NumPy; reference formulas for the tests and the docs) ---


def consequent_membership(
    tau: np.ndarray, c: float, a_left: float, a_right: float, omega: float
) -> np.ndarray:
    """Credited consequent membership function (eq. 6): Cauchy-shaped with left spread
    a_left / omega and right spread a_right / omega around the centre c."""
    tau = np.asarray(tau, dtype=float)
    spread = np.where(tau <= c, a_left, a_right)
    return 1.0 / (1.0 + (omega * (tau - c) / spread) ** 2)


def alpha_cut_centroid(
    c: np.ndarray, a_left: np.ndarray, a_right: np.ndarray, omega: np.ndarray, mu: np.ndarray
) -> np.ndarray:
    """Centroid of the alpha-cut {tau : mu_B~(tau) >= mu} of eq. 6 at height mu (eq. 12):
    c - (a_LR / omega) sqrt(1/mu - 1) with a_LR = (a_left - a_right) / 2 (eqs. 10-12)."""
    a_lr = (np.asarray(a_left) - np.asarray(a_right)) / 2.0
    return np.asarray(c) - a_lr / np.asarray(omega) * np.sqrt(1.0 / np.asarray(mu) - 1.0)


def centre_average(credits: np.ndarray, strengths: np.ndarray, centroids: np.ndarray) -> float:
    """Centre-average defuzzification over the rules' credited singletons (eq. 13):
    sum_j omega_j mu_j c~_j / sum_j omega_j mu_j."""
    weights = np.asarray(credits) * np.asarray(strengths)
    return float(np.sum(weights * np.asarray(centroids)) / np.sum(weights))
