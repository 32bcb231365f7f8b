"""The RMFC assembled into CasADi Functions: the controller (control law eq. 15, adaptation
law eqs. 24-28, reference model eq. 3) and the closed loop with the plant (eq. 1), the
disturbance (eq. 32) and the measurement noise (spec Sections 1-4), and its initial state.

Owns the Functions' signatures and the closed-loop state layout. The equations are the pure
functions of `rmfc_codegen.laws`, the rule-level expressions those of
`rmfc_codegen.controller` (firing strengths shared between the control law and the
adaptation law, rule work vectorised as dot products with slices of theta, so the generated
C is loops over N and its size does not grow with N; a joint inside its dead zone skips its
rule-level adaptation behind a short-circuiting switch). The closed loop is built twice:
for CasADi's VM, and for generated C with the rule sums in one fused pass
(`rmfc_codegen.rule_sums.ordered_sums`); both perform the same floating-point operations in
the same order, so they give the same bits. A third formulation splits it for the generated
driver (`ClosedLoop.rule_memberships`, `rhs_sums`, `rule_blocks`), which forms the firing
strengths, the rule sums and the rule-level adaptation in C. The names of those modules
are re-exported here (`__all__`).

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

from rmfc_codegen.config import RMFCConfig, validate_config
from rmfc_codegen.controller import (
    ControllerTerms,
    GatedRules,
    RuleBlock,
    ThetaLayout,
    adaptation_law,
    box_violation,
    controller_terms,
    dead_zone_gates,
    distinct_firing,
)
from rmfc_codegen.fuzzy import RuleBase, membership, rule_base
from rmfc_codegen.laws import (
    adaptation_gains,
    box_distance,
    control_law,
    dead_zone,
    disturbance,
    error_matrix,
    lyapunov_matrices,
    lyapunov_matrix,
    parameter_boxes,
    parameter_derivative,
    parameter_rate_raw,
    projection,
    reference_input,
    reference_model,
    sliding_variable,
    synthesis_input,
    vartheta_rate_raw,
)
from rmfc_codegen.rule_sums import SUM_CHUNK, ordered_sums

__all__ = [
    # assembled here
    "ClosedLoop",
    "Controller",
    "PlantFn",
    "as_plant",
    "build_closed_loop",
    "build_controller",
    "initial_state",
    # rmfc_codegen.controller
    "ControllerTerms",
    "GatedRules",
    "RuleBlock",
    "ThetaLayout",
    "adaptation_law",
    "box_violation",
    "controller_terms",
    "dead_zone_gates",
    "distinct_firing",
    # rmfc_codegen.laws
    "adaptation_gains",
    "box_distance",
    "control_law",
    "dead_zone",
    "disturbance",
    "error_matrix",
    "lyapunov_matrices",
    "lyapunov_matrix",
    "parameter_boxes",
    "parameter_derivative",
    "parameter_rate_raw",
    "projection",
    "reference_input",
    "reference_model",
    "sliding_variable",
    "synthesis_input",
    "vartheta_rate_raw",
    # rmfc_codegen.rule_sums
    "SUM_CHUNK",
    "ordered_sums",
]

# A plant is anything that maps (q, qd, tau, t) to qdd on CasADi symbols.
PlantFn = Callable[[ca.MX, ca.MX, ca.MX, ca.MX], ca.MX]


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
    # The closed loop split for the generated driver, which forms the rule sums and the
    # rule-level adaptation itself (in C, one loop each; `rmfc_codegen.driver`):
    # rule_memberships(x, t, noise, p) -> the membership degrees of every input a rule reads
    # (eq. 4), stacked (the driver forms the firing strengths from them);
    # rhs_sums(x, t, noise, p, sums) -> [xdot outside the gated spans (as rhs_still);
    # per joint (a_beta, b_beta, a_omega, b_omega) (`laws.adaptation_gains`); the gates;
    # tau; ghat (a record at the stage's state takes them instead of calling tau_ghat)],
    # sums = [beta_i . mu_i (n); omega_i[:N] . mu_i (n); phi_i (n)]; one `RuleBlock` per
    # joint says where its rules sit.
    rule_memberships: ca.Function | None = None
    rhs_sums: ca.Function | None = None
    rule_blocks: tuple[RuleBlock, ...] = ()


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
    memberships, rhs_sums, blocks = _split_functions(config, controller, accel, sl)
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
        rule_memberships=memberships,
        rhs_sums=rhs_sums,
        rule_blocks=blocks,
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


def _split_functions(
    config: RMFCConfig, controller: Controller, accel: PlantFn, sl: dict[str, slice]
) -> tuple[ca.Function, ca.Function, tuple[RuleBlock, ...]]:
    """(rule_memberships, rhs_sums, rule blocks) of `ClosedLoop`: the closed loop with its
    rule sums as an input and without the firing strengths and the rule-level adaptation,
    for the generated driver. Given the same sums, rhs_sums performs rhs_still's operations
    (the same laws, same order); the memberships are `fuzzy.firing_strengths`' own."""
    n, rules, n_theta = config.n, controller.rules, controller.n_theta
    ad = config.adaptation
    x = ca.MX.sym("x", sl["vartheta"].stop)
    t = ca.MX.sym("t")
    noise = ca.MX.sym("noise", 2 * n)
    theta0 = ca.MX.sym("p", n * n_theta)
    sums = ca.MX.sym("sums", 3 * n)
    q, qd, qm, qdm = (x[sl[k]] for k in ("q", "qd", "qM", "qdM"))
    theta, vartheta = x[sl["theta"]], x[sl["vartheta"]]
    xbar = ca.vertcat(q, qd) + noise
    terms = controller_terms(xbar, qm, qdm, theta, vartheta, t, config, controller.rule_base,
                             controller.P, sums=sums)
    distinct, which = distinct_firing(terms.mu)
    names_in = ["x", "t", "noise", "p"]
    base = controller.rule_base
    read = sorted({k for inputs in base.inputs for k in inputs})
    counts = [config.labels[k].count for k in read]
    at = {k: sum(counts[:j]) for j, k in enumerate(read)}
    memberships = ca.Function(
        "rule_memberships", [x, t, noise, theta0],
        [ca.vertcat(*[membership(xbar[k], config.labels[k]) for k in read])], names_in,
        ["memberships"])
    # only vartheta_dot of the adaptation law is used: theta_dot's nodes are pruned
    _, vartheta_dot = adaptation_law(terms, vartheta, theta0, terms.tau, ad, n, rules)
    gates = dead_zone_gates(terms, ad, n)
    gains = [g for i in range(n)
             for g in adaptation_gains(gates[i], terms.s[i], terms.tau[i], ad, i)]
    qdd = accel(q, qd, terms.tau + disturbance(qd, t, config.disturbance, n), t)
    _, qddm = reference_model(qm, qdm, t, config.reference)
    rest = ca.vertcat(qd, qdd, qdm, qddm, vartheta_dot, *gains, *gates, terms.tau, terms.ghat)
    rhs_sums = ca.Function("rhs_sums", [x, t, noise, theta0, sums], [rest],
                           names_in + ["sums"], ["rest"])
    mu_start = [sum(m.numel() for m in distinct[:j]) for j in range(len(distinct))]
    blocks = tuple(
        RuleBlock(joint=i, theta_start=sl["theta"].start + i * n_theta, p_start=i * n_theta,
                  rules=rules, mu_start=mu_start[which[i]], beta_box=parameter_boxes(ad, i)[0],
                  omega_box=parameter_boxes(ad, i)[1], eps_theta=ad.eps_theta,
                  vartheta_box=(-ad.vartheta_max[i], ad.vartheta_max[i]),
                  memberships=tuple((at[k], config.labels[k].count) for k in base.inputs[i]))
        for i in range(n)
    )
    return memberships, rhs_sums, blocks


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
