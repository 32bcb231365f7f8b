"""CasADi -> C: the closed loop's right-hand side, its outputs, the controller's sample step and
a fixed-step RK4 driver loop, as one deterministic C99 translation unit.

What is generated (every name carries the prefix, default "rmfc"):

- `<p>_rhs(x, t, noise, p) -> xdot`, `<p>_outputs(x, t, noise, p) -> [tau; ghat; box]`
  (p = theta0, the sigma-modification's anchor), `<p>_box(x) -> box violation` (the
  closed loop's `box_violation`, for the driver's per-step check) and, when the closed loop
  carries its controller, `<p>_control(xbar, qM, qdM, theta, vartheta, t) -> tau` and
  `<p>_controller_step(state, qbar, qdbar, t, theta0) -> (state_next, tau)`: one sample
  period of the controller (RK4 of [qM, qdM, theta, vartheta] with the measurement and tau
  held, tau computed at the start of the period). All with CasADi's calling convention
  `int f(const casadi_real** arg, casadi_real** res, casadi_int* iw, casadi_real* w, int mem)`.
- `<p>_tau_ghat(x, t, noise, p) -> [tau; ghat]`: outputs without the box violation, what
  the driver's records call.
- `<p>_rhs_dae(t, x, z, p, u) -> (ode, alg, quad, zero)`: rhs in the signature of a CasADi
  integrator's DAE (`dae_function`), for the "integrator" backend.
- with the closed loop's dead-zone gates (`build.ClosedLoop.gates`): `<p>_gates(x, t, noise,
  p) -> gate per joint` and `<p>_rhs_still(x, t, noise, p) -> xdot outside the gated spans`;
  with its split for the driver (`rule_blocks`): `<p>_rule_memberships(x, t, noise, p) ->
  membership degrees` and `<p>_rhs_sums(x, t, noise, p, sums) -> [xdot outside the gated spans;
  gains; gates; tau; ghat]`.
- `<p>_drive(...)`: classical RK4 over many steps in C (no Python per step), noise held per
  noise period, decimated records [q, qd, qM, qdM, vartheta, tau, ghat] and the largest box
  violation over every step (`driver_source` documents the arguments). Its RK4 sums are the
  VM backend's (simulate.rk4_step); it skips spans a dead zone holds still, and with the
  split forms the rule sums in lanes and the rule-level adaptation in C (`rmfc_codegen.driver`:
  the VM's values to rounding; without the split, bit for bit).

The rule layer stays vectorised loops (the build stage forms it as MX Kronecker products), so
the source size does not grow with N (`shared/codegen-facts.md`). The text is a pure function
of the closed loop and the options: no time stamps, paths or addresses.

Owns which Functions are generated and under what names (eq. 15's control, the controller's
sample step over eqs. 3 and 24-28, the closed loop's rhs) and the assembly of the unit. The
pieces live apart, and their names are re-exported here (`__all__`): the data types in
`rmfc_codegen.c_model`, CasADi's C and its post-processing (small, fast, warning-free C) in
`rmfc_codegen.c_source`, the driver loop in `rmfc_codegen.driver` (C text in
`templates/driver.c.j2`).
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from dataclasses import replace

import casadi as ca

from rmfc_codegen.c_model import (
    GENERATOR_VERSION,
    RECORD_FIELDS,
    FunctionSpec,
    GeneratedModel,
    GenerateOptions,
    Layout,
)
from rmfc_codegen.c_source import (
    banner,
    casadi_source,
    cdef_source,
    dependency_span,
    function_spec,
    inline_minmax,
    silence_unused,
    static_helpers,
    strip_zeros_table,
    with_c_work,
    work_sizes,
)
from rmfc_codegen.driver import driver_source
from rmfc_codegen.errors import GenerateError

__all__ = [
    # generated here
    "box_function",
    "closed_loop_functions",
    "controller_step_function",
    "dae_function",
    "gated_spans",
    "generate",
    "generate_functions",
    "layout_of",
    "renamed",
    "rule_blocks",
    "tau_ghat_function",
    # rmfc_codegen.c_model
    "GENERATOR_VERSION",
    "RECORD_FIELDS",
    "FunctionSpec",
    "GeneratedModel",
    "GenerateOptions",
    "Layout",
    # rmfc_codegen.c_source
    "banner",
    "casadi_source",
    "cdef_source",
    "dependency_span",
    "function_spec",
    "inline_minmax",
    "silence_unused",
    "static_helpers",
    "strip_zeros_table",
    "with_c_work",
    "work_sizes",
    # rmfc_codegen.driver
    "driver_source",
    # rmfc_codegen.errors
    "GenerateError",
]


# --- CasADi Functions to generate ------------------------------------------------------------


def renamed(f: ca.Function, name: str) -> ca.Function:
    """`f` under a new name. An MX Function is inlined (no extra call layer in the C); any
    other kind is called from a thin MX wrapper."""
    args = [ca.MX.sym(f.name_in(i), f.sparsity_in(i)) for i in range(f.n_in())]
    inline = f.is_a("MXFunction")
    outs = f.call(args, inline, False)
    return ca.Function(name, args, outs, f.name_in(), f.name_out())


def box_function(closed_loop: object, n: int, name: str) -> ca.Function:
    """`box(x)`: the closed loop's `box_violation`, or else entry 2n of `outputs(x, 0, 0, 0)`
    with the MX graph inlined, so that CasADi keeps only the nodes the box violation needs."""
    own = getattr(closed_loop, "box_violation", None)
    if isinstance(own, ca.Function):
        return renamed(own, name)
    outputs = closed_loop.outputs
    x = ca.MX.sym("x", outputs.sparsity_in(0))
    args = [x] + [ca.MX.zeros(outputs.sparsity_in(i)) for i in range(1, outputs.n_in())]
    y = outputs.call(args, outputs.is_a("MXFunction"), False)[0]
    return ca.Function(name, [x], [y[2 * n]], ["x"], ["box_violation"])


def controller_step_function(controller: object, sample_period: float, name: str) -> ca.Function:
    """`controller_step(state, qbar, qdbar, t, theta0) -> (state_next, tau)` over one sample
    period h.

    state = [qM (n), qdM (n), theta (n(2N+1)), vartheta (n)]; theta0 is the adaptation's
    sigma-modification anchor. The measurement xbar and the torque tau (computed from the
    state at t, eq. 15) are held over the period, as a sampled controller applies them;
    [qM, qdM, theta, vartheta] advance by one classical RK4 step of the reference model
    (eq. 3) and the adaptation law (eqs. 24-28).
    """
    n = int(controller.n)
    n_th = n * int(controller.n_theta)
    state = ca.MX.sym("state", 2 * n + n_th + n)
    qbar, qdbar = ca.MX.sym("qbar", n), ca.MX.sym("qdbar", n)
    t = ca.MX.sym("t")
    theta0 = ca.MX.sym("theta0", n_th)
    xbar = ca.vertcat(qbar, qdbar)
    h = float(sample_period)

    def split(z: ca.MX) -> tuple[ca.MX, ca.MX, ca.MX, ca.MX]:
        return z[:n], z[n : 2 * n], z[2 * n : 2 * n + n_th], z[2 * n + n_th :]

    tau = controller.control(xbar, *split(state), t)

    def f(z: ca.MX, tz: ca.MX) -> ca.MX:
        qm, qdm, th, vt = split(z)
        dqm, ddqm = controller.reference(qm, qdm, tz)
        dth, dvt = controller.adaptation(xbar, qm, qdm, th, vt, tz, tau, theta0)
        return ca.vertcat(dqm, ddqm, dth, dvt)

    k1 = f(state, t)
    k2 = f(state + (h / 2) * k1, t + h / 2)
    k3 = f(state + (h / 2) * k2, t + h / 2)
    k4 = f(state + h * k3, t + h)
    nxt = state + (h / 6) * (k1 + 2 * k2 + 2 * k3 + k4)
    return ca.Function(
        name,
        [state, qbar, qdbar, t, theta0],
        [nxt, tau],
        ["state", "qbar", "qdbar", "t", "theta0"],
        ["state_next", "tau"],
    )


def dae_function(rhs: ca.Function, lay: Layout, name: str) -> ca.Function:
    """The closed loop as a CasADi integrator's DAE Function over one step from t_k = u[0]:
    (t, x, z, p, u) -> (ode, alg, quad, zero) (`casadi.dyn_in()`, `dyn_out()`; z, alg,
    quad, zero empty), ode = rhs(x, u[0] + t, u[1:], p): the held noise u[1:] is the
    integrator's piecewise-constant control, theta0 its parameter. An external of it is the
    integrator's DAE as it stands (no MX wrapper copying x and p on every call); in the C
    the slices of u are pointer offsets, and rhs is called, not inlined (one body)."""
    t = ca.MX.sym("t")
    x = ca.MX.sym("x", lay.n_x)
    z = ca.MX.sym("z", 0, 1)
    par = ca.MX.sym("p", lay.n_p)
    u = ca.MX.sym("u", 1 + 2 * lay.n)
    ode = rhs(x, u[0] + t, u[1:], par)
    empty = ca.MX(0, 1)
    return ca.Function(name, [t, x, z, par, u], [ode, empty, empty, empty],
                       ca.dyn_in(), ca.dyn_out())


def tau_ghat_function(outputs: ca.Function, n: int, name: str) -> ca.Function:
    """`tau_ghat(x, t, noise, p)`: the first 2n entries [tau; ghat] of `outputs`, its MX graph
    inlined so that CasADi keeps only the nodes they need. The driver's records need no box
    violation (it checks the box after every step itself), and in `outputs` that one
    entry (maxima over every parameter) cost as much as the rest."""
    args = [ca.MX.sym(outputs.name_in(i), outputs.sparsity_in(i)) for i in range(outputs.n_in())]
    y = outputs.call(args, outputs.is_a("MXFunction"), False)[0]
    return ca.Function(name, args, [y[: 2 * n]], outputs.name_in(), ["tau_ghat"])


def _span(s: slice, n_x: int) -> tuple[int, int]:
    start, stop, stride = s.indices(n_x)
    if stride != 1:
        raise GenerateError(f"state slice {s} must be contiguous")
    return start, stop


def layout_of(closed_loop: object) -> Layout:
    """Record layout from the closed loop's slices (`q`, `qd`, `qM`, `qdM`, `vartheta`), with
    its Functions' shapes checked: rhs and outputs take (x, t, noise, p)."""
    n_x = int(closed_loop.n_x)
    rhs, outputs = closed_loop.rhs, closed_loop.outputs
    n = rhs.nnz_in(2) // 2
    for name, f in (("rhs", rhs), ("outputs", outputs)):
        if f.n_in() != 4 or f.nnz_in(0) != n_x or f.nnz_in(1) != 1 or f.nnz_in(2) != 2 * n:
            raise GenerateError(f"{name} must take (x[{n_x}], t, noise[{2 * n}], p); has {f}")
    n_p = rhs.nnz_in(3)
    if outputs.nnz_in(3) != n_p:
        raise GenerateError(f"rhs and outputs must take the same p; have {rhs}, {outputs}")
    if rhs.nnz_out(0) != n_x:
        raise GenerateError(f"rhs must give xdot[{n_x}]; has {rhs}")
    if outputs.nnz_out(0) != 2 * n + 1:
        raise GenerateError(f"outputs must give [tau; ghat; box] ({2 * n + 1}); has {outputs}")
    spans = {k: _span(getattr(closed_loop, k), n_x) for k in ("q", "qd", "qM", "qdM", "vartheta")}
    for k, (start, stop) in spans.items():
        if stop - start != n:
            raise GenerateError(f"slice {k} has {stop - start} entries, needs n = {n}")
    return Layout(n=n, n_x=n_x, n_p=n_p, n_y=2 * n + 1, gated=gated_spans(closed_loop, n_x),
                  **spans)


def gated_spans(closed_loop: object, n_x: int) -> tuple[tuple[int, int], ...]:
    """The closed loop's `gated` spans, checked against its `gates` Function: one disjoint,
    ordered span of x per gate; () if it has no gates function."""
    gates = getattr(closed_loop, "gates", None)
    if not isinstance(gates, ca.Function):
        return ()
    spans = tuple((int(a), int(b)) for a, b in getattr(closed_loop, "gated", ()))
    rhs = closed_loop.rhs
    if gates.n_in() != 4 or any(gates.nnz_in(i) != rhs.nnz_in(i) for i in range(4)):
        raise GenerateError(f"gates must take the inputs of rhs (x, t, noise, p); has {gates}")
    if gates.n_out() != 1 or gates.nnz_out(0) != len(spans) or not spans:
        raise GenerateError(f"gates must give one entry per gated span ({len(spans)}); has {gates}")
    last = 0
    for a, b in spans:
        if not last <= a < b <= n_x:
            raise GenerateError(f"gated spans must be ordered, disjoint and within x: {spans}")
        last = b
    still = getattr(closed_loop, "rhs_still", None)
    n_rest = n_x - sum(b - a for a, b in spans)
    if not isinstance(still, ca.Function) or still.n_out() != 1 or still.nnz_out(0) != n_rest:
        raise GenerateError(f"a closed loop with gates needs rhs_still -> xdot outside the "
                            f"gated spans ({n_rest} entries); has {still}")
    return spans


def rule_blocks(closed_loop: object, lay: Layout) -> tuple:
    """The closed loop's `rule_blocks` (`build.RuleBlock`, one per gated span) if it offers
    the driver's split (`rule_memberships`, `rhs_sums`) and gates, checked against the
    spans; else () (the driver then calls rhs / rhs_still)."""
    blocks = tuple(getattr(closed_loop, "rule_blocks", ()) or ())
    mu_fn = getattr(closed_loop, "rule_memberships", None)
    sums_fn = getattr(closed_loop, "rhs_sums", None)
    if not (blocks and lay.gated and isinstance(mu_fn, ca.Function)
            and isinstance(sums_fn, ca.Function)):
        return ()
    n_rest = lay.n_x - sum(b - a for a, b in lay.gated)
    if len(blocks) != len(lay.gated) or any(
            (blk.theta_start, blk.theta_start + 2 * blk.rules + 1) != span
            for blk, span in zip(blocks, lay.gated, strict=True)):
        raise GenerateError(f"rule blocks must tile the gated spans {lay.gated}")
    if sums_fn.n_in() != 5 or sums_fn.nnz_in(4) != 3 * lay.n or (
            sums_fn.nnz_out(0) != n_rest + 7 * lay.n):
        raise GenerateError(f"rhs_sums must take (x, t, noise, p, sums[{3 * lay.n}]) and give "
                            f"{n_rest + 7 * lay.n} entries; has {sums_fn}")
    return blocks


def _for_codegen(closed_loop: object, key: str) -> ca.Function:
    """closed_loop.<key>, or its formulation for generated C where the closed loop has one
    (`build.ClosedLoop.rhs_codegen`: same inputs, outputs and bits, faster C)."""
    own = getattr(closed_loop, f"{key}_codegen", None)
    return own if isinstance(own, ca.Function) else getattr(closed_loop, key)


def closed_loop_functions(closed_loop: object, options: GenerateOptions) -> dict[str, ca.Function]:
    """The CasADi Functions to generate, keyed by the suffix of their C name."""
    p = options.prefix
    lay = layout_of(closed_loop)
    funcs = {
        "rhs": renamed(_for_codegen(closed_loop, "rhs"), f"{p}_rhs"),
        "outputs": renamed(_for_codegen(closed_loop, "outputs"), f"{p}_outputs"),
        "box": box_function(closed_loop, lay.n, f"{p}_box"),
    }
    funcs["tau_ghat"] = tau_ghat_function(funcs["outputs"], lay.n, f"{p}_tau_ghat")
    funcs["rhs_dae"] = dae_function(funcs["rhs"], lay, f"{p}_rhs_dae")
    if lay.gated:
        funcs["gates"] = renamed(closed_loop.gates, f"{p}_gates")
        funcs["rhs_still"] = renamed(closed_loop.rhs_still, f"{p}_rhs_still")
        if rule_blocks(closed_loop, lay):
            funcs["rule_memberships"] = renamed(closed_loop.rule_memberships,
                                                f"{p}_rule_memberships")
            funcs["rhs_sums"] = renamed(closed_loop.rhs_sums, f"{p}_rhs_sums")
    controller = getattr(closed_loop, "controller", None)
    if controller is not None:
        period = options.sample_period
        if period is None:
            period = controller.config.noise.period
        funcs["control"] = renamed(controller.control, f"{p}_control")
        funcs["controller_step"] = controller_step_function(
            controller, period, f"{p}_controller_step"
        )
    return funcs


def generate_functions(
    functions: Mapping[str, ca.Function],
    lay: Layout,
    options: GenerateOptions,
    blocks: tuple = (),
) -> GeneratedModel:
    """Generate C for already-named Functions (keys: "rhs", "outputs", "box", optional
    "tau_ghat" (the driver's records then call it instead of outputs), "control",
    "controller_step", "gates", "rhs_still", and with `blocks` (`rule_blocks`)
    "rule_memberships" and "rhs_sums") plus the driver."""
    lay = replace(lay, box_reads=dependency_span(functions["box"], lay.n_x))
    body = casadi_source(functions, options)
    sizes = work_sizes(body)
    specs = {k: with_c_work(function_spec(f), sizes) for k, f in functions.items()}
    text = (
        banner(options.prefix, lay, specs) + body
        + driver_source(options.prefix, specs, lay, blocks if "rhs_sums" in specs else ())
    )
    return GeneratedModel(
        prefix=options.prefix,
        source=text,
        cdef=cdef_source(options.prefix, tuple(functions), options.casadi_int),
        functions=tuple(specs.values()),
        layout=lay,
        casadi_int=options.casadi_int,
    )


def generate(closed_loop: object, options: GenerateOptions | None = None) -> GeneratedModel:
    """Generate the C of `closed_loop` (a `build.ClosedLoop`, or anything with `rhs`,
    `outputs`, `n_x`, the state slices and optionally `controller`)."""
    options = options or GenerateOptions()
    if not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", options.prefix):
        raise GenerateError(f"prefix {options.prefix!r} must be a C identifier")
    lay = layout_of(closed_loop)
    return generate_functions(closed_loop_functions(closed_loop, options), lay, options,
                              rule_blocks(closed_loop, lay))
