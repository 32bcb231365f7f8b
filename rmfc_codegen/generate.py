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
  p) -> gate per joint` and `<p>_rhs_still(x, t, noise, p) -> xdot outside the gated spans`,
  which the driver calls instead of rhs while every gate is 0.
- `<p>_drive(...)`: classical RK4 over many steps in C (no Python per step), noise held per
  noise period, decimated records [q, qd, qM, qdM, vartheta, tau, ghat] and the largest box
  violation over every step (`driver_source` documents the arguments). Its arithmetic is the
  VM backend's, operation for operation (simulate.rk4_step), so the two agree bit for bit;
  with gates it leaves out only additions of exact zeros (spans a dead zone holds still).

The rule layer stays vectorised loops (the build stage forms it as MX Kronecker products), so
the source size does not grow with N (`shared/codegen-facts.md`). The text is a pure function
of the closed loop and the options: no time stamps, paths or addresses. Post-processing
keeps it small, fast and warning-free under `gcc -std=c99 -Wall -Wextra -pedantic`:
CasADi's `casadi_zeros[n_x]` table (a fallback for NULL input pointers; 750 kB at n = 3) is
dropped, so every input pointer must be non-NULL (our callers always pass all of them);
unused `iw`, `w`, `mem` parameters get `(void)` casts; CasADi's runtime helpers become
`static inline` and fmax/fmin comparisons instead of libm calls (both for vectorisation).
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from dataclasses import dataclass, replace

import casadi as ca
import numpy as np

from rmfc_codegen import __version__

# Bump when the emitted text changes for the same input (part of the compile cache key too).
GENERATOR_VERSION = "1"

RECORD_FIELDS = ("q", "qd", "qM", "qdM", "vartheta", "tau", "ghat")  # simulate.py's order


class GenerateError(ValueError):
    """The closed loop does not have the shape the generator needs (message says which)."""


@dataclass(frozen=True)
class GenerateOptions:
    """Options of the generated C.

    `prefix` starts every exported symbol. `casadi_int` is CasADi's integer type (its default
    `long long int`; the cffi declarations follow it). `sample_period` is the period of
    `<prefix>_controller_step` (None: the configured noise period, i.e. one measurement per
    sample). `keep_zeros_table` keeps CasADi's NULL-input fallback table.
    """

    prefix: str = "rmfc"
    casadi_int: str = "long long int"
    sample_period: float | None = None
    keep_zeros_table: bool = False


@dataclass(frozen=True)
class FunctionSpec:
    """Calling facts of one generated CasADi function (all dense vectors)."""

    name: str  # exported C symbol
    nnz_in: tuple[int, ...]
    nnz_out: tuple[int, ...]
    sz_arg: int
    sz_res: int
    sz_iw: int
    sz_w: int
    n_instructions: int


@dataclass(frozen=True)
class Layout:
    """Where the recorded quantities sit in x and in the outputs vector y."""

    n: int
    n_x: int
    n_p: int  # entries of p = theta0, the last input of rhs and outputs
    n_y: int
    q: tuple[int, int]  # (start, stop) into x
    qd: tuple[int, int]
    qM: tuple[int, int]  # noqa: N815 - paper name
    qdM: tuple[int, int]  # noqa: N815 - paper name
    vartheta: tuple[int, int]
    box_reads: tuple[int, int] = (0, 0)  # span of x the box function depends on (set by generate)
    # per gate of `<p>_gates`, the (start, stop) of x whose derivative is exactly 0 when the
    # gate is 0 (build.ClosedLoop.gated); () without a gates function
    gated: tuple[tuple[int, int], ...] = ()

    @property
    def record_width(self) -> int:
        """Entries of one driver record: seven n-vectors (RECORD_FIELDS)."""
        return 7 * self.n


@dataclass(frozen=True)
class GeneratedModel:
    """One generated translation unit and what a caller needs to use it."""

    prefix: str
    source: str
    cdef: str  # cffi declarations of the exported entry points
    functions: tuple[FunctionSpec, ...]
    layout: Layout
    casadi_int: str

    def function(self, key: str) -> FunctionSpec:
        """The spec of `<prefix>_<key>` (e.g. key "rhs")."""
        name = f"{self.prefix}_{key}"
        for spec in self.functions:
            if spec.name == name:
                return spec
        raise KeyError(f"{name} is not in the generated model ({[f.name for f in self.functions]})")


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


def dependency_span(f: ca.Function, n_x: int) -> tuple[int, int]:
    """(first, last + 1) of the entries of input 0 that output 0 of `f` structurally depends
    on (the whole of x if that cannot be told)."""
    try:
        deps = np.asarray(f.sparsity_jac(0, 0).get_col(), dtype=int)
    except RuntimeError:
        return 0, n_x
    if deps.size == 0:
        return 0, 0
    return int(deps.min()), int(deps.max()) + 1


def function_spec(f: ca.Function) -> FunctionSpec:
    for i in range(f.n_in()):
        if not f.sparsity_in(i).is_dense():
            raise GenerateError(f"{f.name()}: input {f.name_in(i)} must be dense")
    for i in range(f.n_out()):
        if not f.sparsity_out(i).is_dense():
            raise GenerateError(f"{f.name()}: output {f.name_out(i)} must be dense")
    return FunctionSpec(
        name=f.name(),
        nnz_in=tuple(f.nnz_in(i) for i in range(f.n_in())),
        nnz_out=tuple(f.nnz_out(i) for i in range(f.n_out())),
        sz_arg=int(f.sz_arg()),
        sz_res=int(f.sz_res()),
        sz_iw=int(f.sz_iw()),
        sz_w=int(f.sz_w()),
        n_instructions=int(f.n_instructions()),
    )


# --- C text ----------------------------------------------------------------------------------

_ZEROS_DECL = re.compile(r"static const casadi_real casadi_zeros\[\d+\] = \s*\{0\.\};\n\n?")
# (also `arg[i] ? arg[i]+offset : casadi_zeros`, a mapaccum stepping through its inputs)
_ZEROS_USE = re.compile(r"(arg\[\d+\]) \? (\1(?:\+\d+)?) : casadi_zeros")
_WORKER_SIG = re.compile(
    r"(static int casadi_f\d+\(const casadi_real\*\* arg, casadi_real\*\* res, casadi_int\* iw, "
    r"casadi_real\* w, int mem\) \{\n)"
)
_RELEASE_SIG = re.compile(r"(CASADI_SYMBOL_EXPORT void \w+_release\(int mem\) \{\n)")


def strip_zeros_table(text: str) -> str:
    """Drop CasADi's NULL-input fallback table `casadi_zeros` (and its uses); callers then
    must pass every input. Left alone if the table is used in any other way."""
    stripped = _ZEROS_USE.sub(r"\2", text)
    stripped = _ZEROS_DECL.sub("", stripped)
    stripped = stripped.replace("#define casadi_zeros CASADI_PREFIX(zeros)\n", "")
    return text if "casadi_zeros" in stripped else stripped


def inline_minmax(text: str) -> str:
    """Replace the libm calls in CasADi's `casadi_fmax`/`casadi_fmin` helpers by comparisons
    with the same results (NaN operands ignored, as C99's fmax/fmin do; only the sign of a
    zero result may differ). A libm call per element keeps gcc from vectorising the loop
    around it: this alone halves the projection's cost at -O3."""
    text = text.replace("  return fmax(x, y);\n", "  return (x > y || y != y) ? x : y;\n")
    return text.replace("  return fmin(x, y);\n", "  return (x < y || y != y) ? x : y;\n")


_WORK = re.compile(
    r"CASADI_SYMBOL_EXPORT int (\w+)_work\(casadi_int \*sz_arg, casadi_int\* sz_res, "
    r"casadi_int \*sz_iw, casadi_int \*sz_w\) \{\n"
    r"  if \(sz_arg\) \*sz_arg = (\d+);\n  if \(sz_res\) \*sz_res = (\d+);\n"
    r"  if \(sz_iw\) \*sz_iw = (\d+);\n  if \(sz_w\) \*sz_w = (\d+);"
)


def work_sizes(text: str) -> dict[str, tuple[int, int, int, int]]:
    """(sz_arg, sz_res, sz_iw, sz_w) of each exported function, as the generated C states
    them (they can differ from the Function's own, which describe the virtual machine)."""
    return {m[1]: (int(m[2]), int(m[3]), int(m[4]), int(m[5])) for m in _WORK.finditer(text)}


def with_c_work(spec: FunctionSpec, sizes: Mapping[str, tuple[int, int, int, int]]) -> FunctionSpec:
    """`spec` with work sizes large enough for both the VM's and the C's needs."""
    if spec.name not in sizes:
        raise GenerateError(f"no {spec.name}_work in the generated C")
    arg, res, iw, w = sizes[spec.name]
    return replace(
        spec,
        sz_arg=max(spec.sz_arg, arg),
        sz_res=max(spec.sz_res, res),
        sz_iw=max(spec.sz_iw, iw),
        sz_w=max(spec.sz_w, w),
    )


_HELPER_DEF = re.compile(r"^(casadi_real|casadi_int|void|int) (casadi_\w+\()", re.MULTILINE)


def static_helpers(text: str) -> str:
    """Give CasADi's runtime helpers (casadi_fmax, casadi_dot, ...) internal linkage. As
    global functions in a -fPIC library gcc may not inline them (they could be interposed),
    and a call per element keeps the loops around them scalar; `static inline` also keeps
    -Wunused-function quiet for a helper the file does not use."""
    return _HELPER_DEF.sub(r"static inline \1 \2", text)


def silence_unused(text: str) -> str:
    """(void)-cast the parameters CasADi's worker functions may not use (-Wunused-parameter)."""
    text = _WORKER_SIG.sub(r"\1  (void)arg; (void)res; (void)iw; (void)w; (void)mem;\n", text)
    return _RELEASE_SIG.sub(r"\1  (void)mem;\n", text)


def casadi_source(functions: Mapping[str, ca.Function], options: GenerateOptions) -> str:
    """CasADi's C for `functions` (no header, no main), post-processed (module docstring)."""
    cg = ca.CodeGenerator(
        options.prefix,
        {"with_header": False, "verbose": False, "casadi_int": options.casadi_int},
    )
    for f in functions.values():
        cg.add(f)
    text = cg.dump()
    if not options.keep_zeros_table:
        text = strip_zeros_table(text)
    return silence_unused(static_helpers(inline_minmax(text)))


def _complement(spans: tuple[tuple[int, int], ...], n_x: int) -> list[tuple[int, int]]:
    """The ranges of [0, n_x) outside the given ordered, disjoint spans."""
    out, last = [], 0
    for a, b in spans:
        if a > last:
            out.append((last, a))
        last = b
    if last < n_x:
        out.append((last, n_x))
    return out


def _loops(ranges: list[tuple[int, int]], body: str, indent: str = "    ") -> str:
    return "\n".join(f"{indent}for (i = {a}; i < {b}; ++i) {body}" for a, b in ranges)


def _gated_stage(lay: Layout, stage: int, xs_step: str) -> str:
    """C after RK4 stage `stage` (1-3) of the gated driver. The rest of x: acc and xs from k
    everywhere, as in the plain loop. A gated span only where its gate was 1 in that stage
    (k there is written and meaningful; where the gate is 0 the increment is exactly 0 and
    k may be unwritten): acc accumulates only live terms (acc = 2 k when none was live is
    0 + 2 k exactly), and xs must equal x there: copied once, then kept (sync)."""
    kk = "acc" if stage == 1 else "k"
    rest = _complement(lay.gated, lay.n_x)
    if stage == 1:
        lines = [_loops(rest, f"xs[i] = x[i] + {xs_step} * acc[i];")]
    else:
        lines = [_loops(rest, f"{{ acc[i] += 2 * k[i]; xs[i] = x[i] + {xs_step} * k[i]; }}")]
    g = len(lay.gated)
    for j, (a, b) in enumerate(lay.gated):
        if stage == 1:
            acc_update = f"      live[{j}] = 1;\n"
        else:
            acc_update = (
                f"      if (live[{j}]) for (i = {a}; i < {b}; ++i) acc[i] += 2 * k[i];\n"
                f"      else for (i = {a}; i < {b}; ++i) acc[i] = 2 * k[i];\n"
                f"      live[{j}] = 1;\n"
            )
        lines.append(
            f"    if (g[{(stage - 1) * g + j}] != 0) {{\n"
            + acc_update
            + f"      for (i = {a}; i < {b}; ++i) xs[i] = x[i] + {xs_step} * {kk}[i];\n"
            f"      sync[{j}] = 0;\n"
            f"    }} else {{\n"
            + (f"      live[{j}] = 0;\n" if stage == 1 else "")
            + f"      if (!sync[{j}]) for (i = {a}; i < {b}; ++i) xs[i] = x[i];\n"
            f"      sync[{j}] = 1;\n"
            f"    }}"
        )
    return "\n".join(lines)


def _gated_final(lay: Layout) -> str:
    """C of RK4's last update in the gated driver: x += h/6 (acc + k4) on the rest; on a
    span, only the live terms (acc alone where k4's gate is 0, k4 alone where nothing
    before was live: the same values as with the zeros added)."""
    g = len(lay.gated)
    lines = [_loops(_complement(lay.gated, lay.n_x), "x[i] += sixth * (acc[i] + k[i]);")]
    for j, (a, b) in enumerate(lay.gated):
        lines.append(
            f"    if (g[{3 * g + j}] != 0) {{\n"
            f"      if (live[{j}]) for (i = {a}; i < {b}; ++i) x[i] += sixth * (acc[i] + k[i]);\n"
            f"      else for (i = {a}; i < {b}; ++i) x[i] += sixth * k[i];\n"
            f"      sync[{j}] = 0; moved = 1;\n"
            f"    }} else if (live[{j}]) {{\n"
            f"      for (i = {a}; i < {b}; ++i) x[i] += sixth * acc[i];\n"
            f"      sync[{j}] = 0; moved = 1;\n"
            f"    }}"
        )
    return "\n".join(lines)


def _gated_call(lay: Layout, stage: int, target: str, rhs: str, gates: str, still: str) -> str:
    """C of one stage's evaluation in the gated driver: the gates first; the full rhs into
    `target` if any is 1, else rhs_still into the rest of `target` only."""
    g = len(lay.gated)
    any_on = " || ".join(f"g[{stage * g + j}] != 0" for j in range(g))
    offsets, pos = [], 0
    for a, b in _complement(lay.gated, lay.n_x):
        offsets.append(f"      for (i = {a}; i < {b}; ++i) {target}[i] = r[{pos - a} + i];")
        pos += b - a
    return (
        f"    res[0] = g + {stage * g}; if ({gates}(arg, res, iwork, w, 0)) return -1;\n"
        f"    if ({any_on}) {{\n"
        f"      res[0] = {target}; if ({rhs}(arg, res, iwork, w, 0)) return -1;\n"
        f"    }} else {{\n"
        f"      res[0] = r; if ({still}(arg, res, iwork, w, 0)) return -1;\n"
        + "\n".join(offsets)
        + "\n    }"
    )


def driver_source(prefix: str, specs: Mapping[str, FunctionSpec], lay: Layout) -> str:
    """C of the fixed-step driver `<prefix>_drive`; its comment block documents the call.
    `lay.box_reads` is the span of x that `<prefix>_box` depends on.

    With a gates function (`lay.gated`), each stage also evaluates `<prefix>_gates` and the
    RK4 passes skip the spans whose gates are 0: their increments are exactly 0, so x there
    is unchanged either way (the same values as the full passes, up to the sign of a zero)."""
    rhs, out, box = specs["rhs"], specs["outputs"], specs["box"]
    rec = specs.get("tau_ghat", out)  # what a record calls: [tau; ghat] (or all of outputs)
    gates = specs.get("gates") if lay.gated else None
    still = specs.get("rhs_still") if lay.gated else None
    used = [rhs, out, box, rec] + ([gates, still] if gates else [])
    lo, hi = lay.box_reads
    sz_arg = max(f.sz_arg for f in used)
    sz_res = max(f.sz_res for f in used)
    sz_iw = max([f.sz_iw for f in used] + [1])
    sz_w = max([f.sz_w for f in used] + [1])
    n, nx, ny, width = lay.n, lay.n_x, lay.n_y, lay.record_width
    n_g = len(lay.gated) if gates else 0
    n_rest = nx - sum(b - a for a, b in lay.gated) if gates else 0
    # work = [acc (nx) | xs (nx) | k (nx) | zero noise (2n) | y (ny) | gates (4 n_g) |
    #         rest of xdot (n_rest) | CasADi's work (sz_w)]
    n_work = 3 * nx + 2 * n + ny + 4 * n_g + n_rest + sz_w
    sources = [("x", lay.q[0]), ("x", lay.qd[0]), ("x", lay.qM[0]), ("x", lay.qdM[0]),
               ("x", lay.vartheta[0]), ("y", 0), ("y", n)]  # RECORD_FIELDS
    copies = "\n".join(
        f"  for (i = 0; i < {n}; ++i) row[{j * n} + i] = {src}[{off} + i];"
        for j, (src, off) in enumerate(sources)
    )
    P = prefix  # noqa: N806 - reads like a macro name in the template
    stage_args = ("ts = t; arg[0] = x;", "ts = t + half; arg[0] = xs;", "",
                  "ts = t + h;")
    targets = ("acc", "k", "k", "k")
    if gates:
        evals = [_gated_call(lay, s, targets[s], rhs.name, gates.name, still.name)
                 for s in range(4)]
        after = [
            _gated_stage(lay, 1, "half"),
            _gated_stage(lay, 2, "half"),
            _gated_stage(lay, 3, "h"),
            _gated_final(lay),
        ]
        decl = (f"\n  int sync[{n_g}], live[{n_g}], moved;"
                f"\n  casadi_real *g = work + {3 * nx + 2 * n + ny}, "
                f"*r = work + {3 * nx + 2 * n + ny + 4 * n_g};")
        init = (f"\n  for (i = 0; i < {n_g}; ++i) sync[i] = live[i] = 0; "
                "/* sync: xs == x on span i; live: acc holds a term there */")
        moved0 = "\n    moved = 0;"
        # the box reads x[lo:hi]: it changed if a gated span moved or an increment elsewhere
        # in [lo, hi) is not 0
        rest_box = [(max(a, lo), min(b, hi)) for a, b in _complement(lay.gated, nx)
                    if max(a, lo) < min(b, hi)]
        box_test = "".join(
            f"\n    for (i = {a}; !moved && i < {b}; ++i) moved = acc[i] + k[i] != 0;"
            for a, b in rest_box
        )
    else:
        evals = [f"    res[0] = {targets[s]}; if ({P}_rhs(arg, res, iwork, w, 0)) return -1;"
                 for s in range(4)]
        after = [
            f"    for (i = 0; i < {nx}; ++i) xs[i] = x[i] + half * acc[i];",
            f"    for (i = 0; i < {nx}; ++i) {{ acc[i] += 2 * k[i]; xs[i] = x[i] + half * k[i]; }}",
            f"    for (i = 0; i < {nx}; ++i) {{ acc[i] += 2 * k[i]; xs[i] = x[i] + h * k[i]; }}",
            f"    for (i = 0; i < {nx}; ++i) x[i] += sixth * (acc[i] + k[i]);",
        ]
        decl, init = "\n  int moved;", ""
        moved0 = "\n    moved = 0;"
        box_test = (f"\n    for (i = {lo}; !moved && i < {hi}; ++i) moved = acc[i] + k[i] != 0;"
                    if lo < hi else "")
    w_off = 3 * nx + 2 * n + ny + 4 * n_g + n_rest
    return f"""
/* ---- {P}_drive: fixed-step classical RK4 over {P}_rhs (rmfc-codegen) ---- */

/* Doubles and integers of the work arrays {P}_drive needs; doubles per record. */
CASADI_SYMBOL_EXPORT casadi_int {P}_drive_work_size(void) {{ return {n_work}; }}
CASADI_SYMBOL_EXPORT casadi_int {P}_drive_iwork_size(void) {{ return {sz_iw}; }}
CASADI_SYMBOL_EXPORT casadi_int {P}_record_width(void) {{ return {width}; }}

/* Held noise sample of step `step` (zeros when there are none). */
static const casadi_real* {P}_noise_at(casadi_int step, const casadi_real* noise,
    casadi_int n_noise, casadi_int steps_per_noise, const casadi_real* zero_noise) {{
  casadi_int j;
  if (!noise || n_noise < 1) return zero_noise;
  j = step / steps_per_noise;
  if (j >= n_noise) j = n_noise - 1;
  return noise + j * {2 * n};
}}

/* One record [q, qd, qM, qdM, vartheta, tau, ghat] ({width} doubles) of state x at t. */
static int {P}_record(const casadi_real* x, casadi_real t, const casadi_real* nz,
    const casadi_real* p, casadi_real* row, casadi_real* y, casadi_int* iw, casadi_real* w) {{
  const casadi_real* arg[{sz_arg}];
  casadi_real* res[{sz_res}];
  casadi_int i;
  arg[0] = x; arg[1] = &t; arg[2] = nz; arg[3] = p; res[0] = y;
  if ({rec.name}(arg, res, iw, w, 0)) return 1;
{copies}
  return 0;
}}

/* Advance x (in place) by n_steps classical RK4 steps of size h, from global step k0
   (t_k = t0 + k h, so chunks of one run join exactly). noise: n_noise samples of {2 * n}
   entries, sample j held on steps [j steps_per_noise, (j+1) steps_per_noise) (the last
   one beyond; NULL or n_noise = 0: no noise). p: the {lay.n_p} entries of theta0. Before
   each step k with k % output_every == 0, a record of {width} doubles is appended to out;
   with record_end also after the last step, if its index is a multiple of output_every.
   *box_max becomes the max of itself and the box violation after every step. work, iwork:
   {P}_drive_work_size() doubles, {P}_drive_iwork_size() integers, caller-owned (the
   function is reentrant). Returns the number of records written, or -1 if a generated
   function failed. */
CASADI_SYMBOL_EXPORT casadi_int {P}_drive(casadi_real* x, casadi_real t0, casadi_real h,
    casadi_int k0, casadi_int n_steps, const casadi_real* noise, casadi_int n_noise,
    casadi_int steps_per_noise, const casadi_real* p, casadi_int output_every, int record_end,
    casadi_real* out, casadi_real* box_max, casadi_real* work, casadi_int* iwork) {{
  casadi_real *acc = work, *xs = work + {nx}, *k = work + {2 * nx};
  casadi_real *zero_noise = work + {3 * nx}, *y = work + {3 * nx + 2 * n};
  casadi_real *w = work + {w_off};
  const casadi_real* arg[{sz_arg}];
  casadi_real* res[{sz_res}];
  casadi_real t, ts, v, half = h / 2, sixth = h / 6;
  casadi_int step, i, n_rec = 0;{decl}
  for (i = 0; i < {2 * n}; ++i) zero_noise[i] = 0;{init}
  if (steps_per_noise < 1) steps_per_noise = 1;
  if (output_every < 1) output_every = 1;
  for (step = k0; step < k0 + n_steps; ++step) {{
    /* Every step: a generated function may use arg[] beyond its own inputs as scratch
       (the one-input box check does once it calls a subfunction). */
    arg[1] = &ts; arg[3] = p;
    t = t0 + (casadi_real)step * h;
    arg[2] = {P}_noise_at(step, noise, n_noise, steps_per_noise, zero_noise);
    if (step % output_every == 0) {{
      if ({P}_record(x, t, arg[2], p, out + n_rec * {width}, y, iwork, w)) return -1;
      n_rec++;
    }}
    /* k1 -> acc; the sums below keep the order of x + h/6 (((k1 + 2 k2) + 2 k3) + k4) */
    {stage_args[0]}
{evals[0]}
{after[0]}
    {stage_args[1]} /* k2 */
{evals[1]}
{after[1]}
    /* k3 */
{evals[2]}
{after[2]}
    {stage_args[3]} /* k4 */
{evals[3]}{moved0}
{after[3]}
    /* The box violation reads x[{lo}:{hi}] only: if the step left those entries unchanged
       (zero increments, e.g. every joint in its dead zone), it is the previous one, already
       in *box_max. */{box_test}
    if (moved) {{
      arg[0] = x; res[0] = &v;
      if ({P}_box(arg, res, iwork, w, 0)) return -1;
      if (v > *box_max) *box_max = v;
    }}
  }}
  if (record_end && step % output_every == 0) {{
    t = t0 + (casadi_real)step * h;
    arg[2] = {P}_noise_at(step, noise, n_noise, steps_per_noise, zero_noise);
    if ({P}_record(x, t, arg[2], p, out + n_rec * {width}, y, iwork, w)) return -1;
    n_rec++;
  }}
  return n_rec;
}}
"""


def cdef_source(prefix: str, keys: tuple[str, ...], casadi_int: str) -> str:
    """cffi declarations of the entry points (casadi_real is double; casadi_int as given)."""
    ci = casadi_int
    lines = []
    for key in keys:
        f = f"{prefix}_{key}"
        lines += [
            f"int {f}(const double** arg, double** res, {ci}* iw, double* w, int mem);",
            f"int {f}_work({ci}* sz_arg, {ci}* sz_res, {ci}* sz_iw, {ci}* sz_w);",
        ]
    lines += [
        f"{ci} {prefix}_drive_work_size(void);",
        f"{ci} {prefix}_drive_iwork_size(void);",
        f"{ci} {prefix}_record_width(void);",
        f"{ci} {prefix}_drive(double* x, double t0, double h, {ci} k0, {ci} n_steps, "
        f"const double* noise, {ci} n_noise, {ci} steps_per_noise, const double* p, "
        f"{ci} output_every, int record_end, double* out, double* box_max, double* work, "
        f"{ci}* iwork);",
    ]
    return "\n".join(lines) + "\n"


def banner(prefix: str, lay: Layout, specs: Mapping[str, FunctionSpec]) -> str:
    """A comment naming what the file holds (data only: no dates, hosts or paths)."""
    sizes = ", ".join(f"{s.name} ({s.n_instructions} MX instructions)" for s in specs.values())
    return (
        f"/* Generated by rmfc-codegen {__version__} (generator {GENERATOR_VERSION}), "
        f"CasADi {ca.__version__}.\n"
        f"   Closed loop of {lay.n} joints, {lay.n_x} states. Entry points: {sizes},\n"
        f"   {prefix}_drive. Every input pointer must be non-NULL. */\n"
    )


def generate_functions(
    functions: Mapping[str, ca.Function], lay: Layout, options: GenerateOptions
) -> GeneratedModel:
    """Generate C for already-named Functions (keys: "rhs", "outputs", "box", optional
    "tau_ghat" (the driver's records then call it instead of outputs), "control",
    "controller_step") plus the driver."""
    lay = replace(lay, box_reads=dependency_span(functions["box"], lay.n_x))
    body = casadi_source(functions, options)
    sizes = work_sizes(body)
    specs = {k: with_c_work(function_spec(f), sizes) for k, f in functions.items()}
    text = (
        banner(options.prefix, lay, specs) + body + driver_source(options.prefix, specs, lay)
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
    return generate_functions(closed_loop_functions(closed_loop, options), lay, options)
