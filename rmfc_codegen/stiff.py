"""A linearly implicit integrator of the closed loop for its one stiff block: ROS2, the
2-stage Rosenbrock-W method of Verwer, Spee, Blom and Hundsdorfer (SIAM J. Sci. Comput. 20,
1999), gamma = 1 + 1/sqrt(2), L-stable, order 2 with any approximation W of I - gamma h J.

Why: inside the boundary layer of tanh(s_i phi_i / eps) (eq. 15's robust term
a_LR_i phi_i = vartheta_i tanh(s_i phi_i / eps) phi_i, s_i = b^T P_i e_i) the closed loop
has one fast pole per joint, 1e4-8e5 /s along the paper's runs, far outside classical RK4's
stability interval (|lambda h| <= 2.785) at any step that is cheap. Everything else (the
adaptation's 2 500 states, the reference model) is slow.

The step (autonomous form, t a state with zero Jacobian column; this keeps order 2 because
ROS2 is a W-method):

    W k1 = f(x_n, t_n)
    W k2 = f(x_n + h k1, t_n + h) - 2 k1
    x_{n+1} = x_n + (3/2) h k1 + (1/2) h k2,        W = I - gamma h J.

J is zero outside the plant rows and columns (q, qd); there it is the derivative of
[qd; qdd] through the stiff term only (`stiff_terms`):

    d qdd / d q  = B diag(a),  d qdd / d qd = B diag(d),  B = d qdd / d tau (= H(q)^-1),
    a_i = p21_i dtau_i/ds_i,  d_i = p22_i dtau_i/ds_i,
    dtau_i/ds_i = -vartheta_i phi_i^2 (1 - tanh^2(s_i phi_i / eps)) / (eps ghat_i)   (eq. 15).

So W is the identity on the adaptive and reference states (there ROS2 is Heun's explicit
trapezoidal rule, x + h/2 (f0 + f1)) and each stage solves one n x n system
(`plant_solve`). Per step: two rhs evaluations and one controller evaluation (which also
gives the step's tau and ghat), against RK4's four rhs evaluations.

Also ETD2 (`etd2_step`, docs/exponential-layer.md), exponential in the same block (phi_1,
phi_2 of h L from rmfc_codegen.exponential), with substeps where a step crosses the layer;
its compiled loop evaluates each stage split as the RK4 driver does (`rmfc_codegen.driver`,
`build.ClosedLoop.rhs_sums`: the rule sums and theta_dot in C), so it agrees with the VM to
rounding (1e-12 relative on a step), not bit for bit.
Backends (`run_vm`, `run_compiled`) evaluate the same interval Function (`interval_fn`), by
CasADi's VM or as generated C compiled by cffi."""

from __future__ import annotations

import math
import weakref
from dataclasses import dataclass, replace

import casadi as ca
import numpy as np

from rmfc_codegen.build import ClosedLoop, as_plant, controller_terms, disturbance
from rmfc_codegen.c_model import GeneratedModel, GenerateOptions
from rmfc_codegen.c_source import (
    casadi_source,
    dependency_span,
    function_spec,
    with_c_work,
    work_sizes,
)
from rmfc_codegen.compile import CompiledModel, load, simulation_flags
from rmfc_codegen.driver import stiff_driver_source
from rmfc_codegen.exponential import etd2_combine, etd_factors, plant_solve
from rmfc_codegen.generate import box_function, layout_of, renamed, rule_blocks
from rmfc_codegen.run_plan import Plan, TauAccumulator, TauRun

# ROS2's gamma (Verwer et al. 1999): 1 + 1/sqrt(2) makes the method L-stable.
GAMMA = 1.0 + 1.0 / math.sqrt(2.0)
# Steps per cffi call of the compiled ROS2 loop (about 0.1 s of wall time at n = 2).
COMPILED_CHUNK_STEPS = 4000
# Prefix of the generated C of the ROS2 integrator (its own translation unit).
STIFF_PREFIX = "rmfc_ros2"
# The same for the exponential integrator ETD2 (method "etd2", `etd2_step`).
ETD_PREFIX = "rmfc_etd2"
# ETD2's crossing substeps: a step whose tanh(s_i phi_i / eps) at the stage point moves by
# more than CROSSING_JUMP (of its range 2) in any joint is redone as CROSSING_SUBSTEPS ETD2
# steps of h / CROSSING_SUBSTEPS (without it, a step that starts saturated crosses the layer
# explicitly and tau overshoots by up to 100 N m: docs/exponential-layer.md).
CROSSING_JUMP = 0.5
CROSSING_SUBSTEPS = 8
# The methods of this module: name -> (prefix of its C, loop template).
METHODS = {"ros2": (STIFF_PREFIX, "ros2_driver.c.j2"), "etd2": (ETD_PREFIX, "etd2_driver.c.j2")}


@dataclass(frozen=True, eq=False)
class StiffLoop:
    """A closed loop with what ROS2 needs: `terms(x, t, noise, p) -> (a, d, B, tau, ghat)`
    (the factors of J's plant block, see the module docstring) and the rhs it integrates
    (the VM formulation, or the one for generated C with `codegen`)."""

    cl: ClosedLoop
    terms: ca.Function
    rhs: ca.Function
    codegen: bool
    # terms with the rule sums as a fifth input (`stiff_terms(sums=True)`), for ETD2's split
    # stage evaluation; None without the closed loop's split (`build.ClosedLoop.rhs_sums`)
    terms_sums: ca.Function | None = None


def stiff_terms(cl: ClosedLoop, plant: object, *, fused: bool = False,
                sums: bool = False) -> ca.Function:
    """(x, t, noise, p) -> (a, d, B, tau, ghat, varphi): J's plant block through eq. 15's
    robust term (module docstring), tau, ghat and varphi = tanh(s phi / eps) of eq. 15 at x.
    `plant` as in `build.as_plant` (the closed loop's own plant: B = d qdd / d tau).
    `sums`: a fifth input, the rule sums (`build.ClosedLoop.rhs_sums`' layout), given
    instead of formed (the split stage evaluation of the generated loops)."""
    ctl, config = cl.controller, cl.config
    n = config.n
    x = ca.MX.sym("x", cl.n_x)
    t = ca.MX.sym("t")
    noise = ca.MX.sym("noise", 2 * n)
    p = ca.MX.sym("p", cl.n_p)
    given = ca.MX.sym("sums", 3 * n) if sums else None
    q, qd = x[cl.q], x[cl.qd]
    terms = controller_terms(
        ca.vertcat(q, qd) + noise, x[cl.qM], x[cl.qdM], x[cl.theta], x[cl.vartheta], t,
        config, ctl.rule_base, ctl.P, fused_sums=fused, sums=given,
    )
    eps = config.adaptation.eps
    dtau_ds = -x[cl.vartheta] * terms.phi**2 * (1 - terms.varphi**2) / (eps * terms.ghat)
    accel = as_plant(plant)
    qs, qds, tau_s, ts = (ca.MX.sym(k, m) for k, m in (("q", n), ("qd", n), ("tau", n), ("t", 1)))
    b_fn = ca.Function("b", [qs, qds, tau_s, ts],
                       [ca.jacobian(accel(qs, qds, tau_s, ts), tau_s)])
    b = b_fn(q, qd, terms.tau + disturbance(qd, t, config.disturbance, n), t)
    a = ca.DM(ctl.P[:, 1, 0]) * dtau_ds
    d = ca.DM(ctl.P[:, 1, 1]) * dtau_ds
    return ca.Function(
        "stiff_terms", [x, t, noise, p] + ([given] if sums else []),
        [a, d, b, terms.tau, terms.ghat, terms.varphi],
        ["x", "t", "noise", "p"] + (["sums"] if sums else []),
        ["a", "d", "B", "tau", "ghat", "varphi"],
    )


def stiff_loop(cl: ClosedLoop, plant: object, *, codegen: bool = False,
               split: bool = False) -> StiffLoop:
    """The closed loop with its stiff terms; `codegen`: the Functions formulated for
    generated C (fused rule sums, `build.ClosedLoop.rhs_codegen`; the same bits); `split`:
    also the stiff terms from given rule sums (`terms_sums`, for `build.ClosedLoop.rhs_sums`)."""
    rhs = cl.rhs_codegen if codegen and cl.rhs_codegen is not None else cl.rhs
    return StiffLoop(cl, stiff_terms(cl, plant, fused=codegen), rhs, codegen,
                     stiff_terms(cl, plant, sums=True) if split else None)


def _check_plant_first(cl: ClosedLoop) -> None:  # the plant block is x[:2n]
    plant = slice(cl.q.start, cl.qd.stop)
    if plant != slice(0, 2 * cl.config.n):
        raise ValueError(f"the stiff integrators need [q; qd] first in x, has {plant}")


def ros2_step(sl: StiffLoop, step: float) -> ca.Function:
    """One ROS2 step (module docstring): (x, t, noise, p) -> (x_next, tau, ghat), tau and
    ghat of eq. 15 at the step's start."""
    cl = sl.cl
    n = cl.config.n
    x = ca.MX.sym("x", cl.n_x)
    t = ca.MX.sym("t")
    nz = ca.MX.sym("noise", 2 * n)
    p = ca.MX.sym("p", cl.n_p)
    h, c = step, GAMMA * step
    a, d, b, tau, ghat = sl.terms(x, t, nz, p)[:5]
    _check_plant_first(cl)

    # W is the identity outside the plant block: there the step is Heun's rule,
    # x + h/2 (f0 + f1), formed without the plant's k's (fewer passes over x).
    xp, xr = x[: 2 * n], x[2 * n :]
    f0 = sl.rhs(x, t, nz, p)
    u1, v1 = plant_solve(f0[:n], f0[n : 2 * n], a, d, b, c)
    k1p, f0r = ca.vertcat(u1, v1), f0[2 * n :]
    f1 = sl.rhs(ca.vertcat(xp + h * k1p, xr + h * f0r), t + h, nz, p)
    r2 = f1[: 2 * n] - 2 * k1p
    u2, v2 = plant_solve(r2[:n], r2[n:], a, d, b, c)
    x_next = ca.vertcat(xp + (1.5 * h) * k1p + (0.5 * h) * ca.vertcat(u2, v2),
                        xr + (0.5 * h) * (f0r + f1[2 * n :]))
    return ca.Function(
        "ros2_step", [x, t, nz, p], [x_next, tau, ghat], ["x", "t", "noise", "p"],
        ["x_next", "tau", "ghat"],
    )


def _etd2_single(sl: StiffLoop, step: float) -> ca.Function:
    """One ETD2RK step (Cox and Matthews 2002) with the plant block's linear part L_n
    (`exponential.plant_matrix`) frozen at the step's start (docs/exponential-layer.md), and
    the stage point's varphi: (x, t, noise, p) -> (x_next, tau, ghat, varphi_0, varphi_1)."""
    cl = sl.cl
    n, h = cl.config.n, step
    x, t = ca.MX.sym("x", cl.n_x), ca.MX.sym("t")
    nz, p = ca.MX.sym("noise", 2 * n), ca.MX.sym("p", cl.n_p)
    _check_plant_first(cl)
    a, d, b, tau, ghat, varphi0 = sl.terms(x, t, nz, p)
    p1, p2 = etd_factors(n, h)(a, d, b)
    f0 = sl.rhs(x, t, nz, p)
    k1 = ca.mtimes(p1, f0[: 2 * n])
    xs = ca.vertcat(x[: 2 * n] + h * k1, x[2 * n :] + h * f0[2 * n :])
    f1 = sl.rhs(xs, t + h, nz, p)
    x_next = ca.vertcat(x[: 2 * n] + h * etd2_combine(k1, f1[: 2 * n] - f0[: 2 * n], p1, p2),
                        x[2 * n :] + (0.5 * h) * (f0[2 * n :] + f1[2 * n :]))
    varphi1 = sl.terms(xs, t + h, nz, p)[5]
    return ca.Function("etd2_single", [x, t, nz, p], [x_next, tau, ghat, varphi0, varphi1])


def etd2_step(sl: StiffLoop, step: float) -> ca.Function:
    """ETD2 (`_etd2_single`: exponential on the plant block's linear part, Heun's rule
    x + h/2 (f0 + f1) on the slow states), redone as CROSSING_SUBSTEPS steps of
    h / CROSSING_SUBSTEPS where varphi at the stage point differs from varphi at x_n by
    more than CROSSING_JUMP in any joint (a step that starts saturated has L_n ~ 0 and
    crosses the layer explicitly; docs/exponential-layer.md). A conditional: only the taken
    branch runs. (x, t, noise, p) -> (x_next, tau, ghat), tau and ghat at the step's start."""
    cl, m = sl.cl, CROSSING_SUBSTEPS
    full, sub = _etd2_single(sl, step), _etd2_single(sl, step / m)
    args = x, t, nz, p = [ca.MX.sym("x", cl.n_x), ca.MX.sym("t"),
                          ca.MX.sym("noise", 2 * cl.config.n), ca.MX.sym("p", cl.n_p)]
    x_full, tau, ghat, v0, v1 = full(*args)
    xs = x
    for j in range(m):
        xs = sub(xs, t + j * (step / m), nz, p)[0]
    xf = ca.MX.sym("x_full", cl.n_x)
    pick = ca.Function.conditional("pick", [ca.Function("keep", [*args, xf], [xf])],
                                   ca.Function("substeps", [*args, xf], [xs]))
    x_next = pick(ca.mmax(ca.fabs(v1 - v0)) > CROSSING_JUMP, *args, x_full)
    return ca.Function("etd2_step", args, [x_next, tau, ghat], ["x", "t", "noise", "p"],
                       ["x_next", "tau", "ghat"])


STEPS = {"ros2": ros2_step, "etd2": etd2_step}


def interval_fn(sl: StiffLoop, step: float, every: int, method: str = "ros2") -> ca.Function:
    """One output interval of `every` steps of `method` (STEPS): (x, box_max, t_row
    (1 x every), noise_cols (2n x every), p) -> (x_end, box_max_end, record, taus).
    record = [q; qd; qM; qdM; vartheta; tau; ghat] at the interval's start (the layout of
    `simulate`'s records); taus the tau of eq. 15 at the start of each step of the interval
    (n x every), reduced to tau's statistics by `run_plan.TauAccumulator`, as for every
    backend; box_max the running max of the box violation after every step."""
    cl = sl.cl
    n = cl.config.n
    one = STEPS[method](sl, step)
    x = ca.MX.sym("x", cl.n_x)
    bmax = ca.MX.sym("box_max")
    t = ca.MX.sym("t")
    nz = ca.MX.sym("noise", 2 * n)
    p = ca.MX.sym("p", cl.n_p)
    x_next, tau, ghat = one(x, t, nz, p)
    acc = ca.Function(
        "ros2_acc", [x, bmax, t, nz, p],
        [x_next, ca.fmax(bmax, cl.box_violation(x_next)), tau, ghat],
    )
    inner = acc.mapaccum("steps", every, [0, 1], [0, 1], {"base": -1}) if every > 1 else acc
    t_row = ca.MX.sym("t_row", 1, every)
    nz_cols = ca.MX.sym("noise_cols", 2 * n, every)
    xs, bs, taus, ghats = inner(x, bmax, t_row, nz_cols, p)
    record = ca.vertcat(x[: 4 * n], x[cl.vartheta], taus[:, 0], ghats[:, 0])
    return ca.Function(
        "ros2_interval", [x, bmax, t_row, nz_cols, p],
        [xs[:, -1], bs[:, -1], record, taus],
        ["x", "box_max", "t", "noise", "p"], ["x_end", "box_max_end", "record", "taus"],
    )


def chunk_fn(interval: ca.Function, samples: int) -> ca.Function:
    """`samples` output intervals of `interval` in one call (x and box_max accumulated; the
    per-interval outputs stacked as columns)."""
    many = interval.mapaccum("intervals", samples, [0, 1], [0, 1], {"base": -1})
    ins = [ca.MX.sym(interval.name_in(i), interval.size1_in(i),
                     interval.size2_in(i) * (samples if i in (2, 3) else 1))
           for i in range(interval.n_in())]
    return ca.Function("ros2_chunk", ins, many(*ins), interval.name_in(), interval.name_out())


def _run(call_chunk, call_one, cl: ClosedLoop, plan: Plan, per_chunk: int,
         every_step: bool) -> TauRun:
    """Loop over chunks of `per_chunk` intervals (then single intervals for the rest)."""
    every = plan.output_every
    intervals = plan.steps // every
    x = np.asarray(plan.x0, dtype=float)
    bmax = float(cl.box_violation(x))
    n = cl.config.n
    rows = (7 * n, n)  # record, taus
    outs: list[list[np.ndarray]] = [[], []]
    done = 0
    while done < intervals:
        count = per_chunk if intervals - done >= per_chunk else 1
        k = np.arange(done * every, (done + count) * every)
        t_row = (plan.t0 + k * plan.step)[None, :]
        nz = plan.noise[k // plan.steps_per_noise].T
        res = (call_chunk if count == per_chunk else call_one)(x, bmax, t_row, nz, plan.theta0)
        # the chunk returns the state after each interval: keep the last
        x = np.asarray(res[0]).ravel(order="F")[-cl.n_x :]
        bmax = float(np.asarray(res[1]).ravel(order="F")[-1])
        for j in range(2):  # column-major, as CasADi stores a dense matrix
            flat = np.asarray(res[2 + j]).ravel(order="F")
            outs[j].append(flat.reshape(rows[j], -1, order="F"))
        done += count
    acc = TauAccumulator(n, every, every_step)
    acc.add(np.hstack(outs[1]).T)
    return acc.run(np.hstack(outs[0]), x, bmax)


_VM_CACHE: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _vm_functions(cl: ClosedLoop, plant: object, step: float, every: int, per_chunk: int,
                  method: str):
    per_loop = _VM_CACHE.setdefault(cl, {})
    key = (step, every, per_chunk, method)
    if key not in per_loop:
        one = interval_fn(stiff_loop(cl, plant), step, every, method)
        per_loop[key] = (chunk_fn(one, per_chunk), one)
    return per_loop[key]


def run_vm(cl: ClosedLoop, plant: object, plan: Plan, every_step: bool = False,
           per_chunk: int = 10, method: str = "ros2") -> TauRun:
    """`method` (STEPS: "ros2" or "etd2") in CasADi's VM."""
    chunk, one = _vm_functions(cl, plant, plan.step, plan.output_every, per_chunk, method)
    return _run(chunk, one, cl, plan, per_chunk, every_step)


_COMPILED: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _gated_pieces(sl: StiffLoop, prefix: str) -> dict[str, ca.Function]:
    """`rhs`, `rhs_still`, `gates` (build.ClosedLoop) in the loop's prefix, `box(x)`."""
    cl = sl.cl
    return {"rhs": renamed(sl.rhs, f"{prefix}_rhs"),
            "rhs_still": renamed(cl.rhs_still, f"{prefix}_rhs_still"),
            "gates": renamed(cl.gates, f"{prefix}_gates"),
            "box": box_function(cl, cl.config.n, f"{prefix}_box")}


def _split_pieces(sl: StiffLoop, prefix: str) -> dict[str, ca.Function]:
    """ETD2's stage functions of the split evaluation (`stage_functions`): the stiff terms
    and `rhs_sums` from the same given sums, their controller terms shared (CSE)."""
    cl = sl.cl
    x, t = ca.MX.sym("x", cl.n_x), ca.MX.sym("t")
    nz, p = ca.MX.sym("noise", 2 * cl.config.n), ca.MX.sym("p", cl.n_p)
    sums = ca.MX.sym("sums", cl.rhs_sums.nnz_in(4))
    args, names = [x, t, nz, p, sums], ["x", "t", "noise", "p", "sums"]
    a, d, b, tau, ghat, varphi = sl.terms_sums.call(args, True, False)
    # without rhs_sums' last 2n entries (tau, ghat): k1_sums gives those on their own
    rest = cl.rhs_sums.call(args, True, False)[0][: -2 * cl.config.n]
    return {"rule_memberships": renamed(cl.rule_memberships, f"{prefix}_rule_memberships"),
            "k1_sums": ca.Function(f"{prefix}_k1_sums", args, [rest, tau, ghat, a, d, b, varphi],
                                   names, ["rest", "tau", "ghat", "a", "d", "B", "varphi"],
                                   {"cse": True}),
            "rhs2_sums": ca.Function(f"{prefix}_rhs2_sums", args, [rest, varphi], names,
                                     ["rest", "varphi"], {"cse": True})}


def stage_functions(sl: StiffLoop, step: float, prefix: str, method: str = "ros2",
                    split: bool = False) -> dict[str, ca.Function]:
    """The pieces of one step of `method` for its compiled loop, each (x, t, noise, p) unless
    stated. ROS2 (templates/ros2_driver.c.j2): `k1` -> (f0, k1 (plant block), tau, ghat, a,
    d, B), the rhs and the stiff terms at the step's start with their controller terms
    shared (CSE); `k1_still`, the same with rhs_still's part of f0 (every gate 0); `rhs`,
    `rhs_still`; `solve(r, a, d, B) -> k`, the plant block's W^-1 r (`plant_solve`). ETD2
    (etd2_driver.c.j2): `k1` / `k1_still` -> (f0, tau, ghat, a, d, B, varphi); `factors`
    / `factors_sub` -> (phi1, phi2) of h L and h L / CROSSING_SUBSTEPS; `rhs2` / `rhs2_still`
    -> (f, varphi) at the stage point; `combine(k1, r2, phi1, phi2) -> k2`. Both: `gates`
    (build.ClosedLoop), `box(x)`. ETD2 with `split` (the closed loop's split, as the RK4
    driver's: `rmfc_codegen.driver`) instead of k1*, rhs2*, gates: `rule_memberships`,
    `k1_sums` (x, t, noise, p, sums) -> (rest, tau, ghat, a, d, B, varphi), `rhs2_sums`
    -> (rest, varphi), rest = `build.ClosedLoop.rhs_sums`' output (the rest of xdot, the
    adaptation's gains, the gates)."""
    cl, c = sl.cl, GAMMA * step
    n = cl.config.n
    x, t = ca.MX.sym("x", cl.n_x), ca.MX.sym("t")
    nz, p = ca.MX.sym("noise", 2 * n), ca.MX.sym("p", cl.n_p)
    args, names = [x, t, nz, p], ["x", "t", "noise", "p"]
    a, d, b, tau, ghat, varphi = sl.terms.call(args, True, False)
    pieces = _gated_pieces(sl, prefix)
    outs = {} if not split else _split_pieces(sl, prefix)
    for key, rhs in () if split else (("", sl.rhs), ("_still", cl.rhs_still)):
        f0 = rhs.call(args, True, False)[0]
        if method == "etd2":
            outs["k1" + key] = ca.Function(
                f"{prefix}_k1{key}", args, [f0, tau, ghat, a, d, b, varphi], names,
                ["f0", "tau", "ghat", "a", "d", "B", "varphi"], {"cse": True})
            outs["rhs2" + key] = ca.Function(f"{prefix}_rhs2{key}", args, [f0, varphi], names,
                                             ["f", "varphi"], {"cse": True})
            continue
        k1 = ca.vertcat(*plant_solve(f0[:n], f0[n : 2 * n], a, d, b, c))
        outs["k1" + key] = ca.Function(f"{prefix}_k1{key}", args, [f0, k1, tau, ghat, a, d, b],
                                       names, ["f0", "k1", "tau", "ghat", "a", "d", "B"],
                                       {"cse": True})
    if method == "etd2":
        k1s, r2s, p1s, p2s = (ca.MX.sym(k, 2 * n, w) for k, w in
                              (("k1", 1), ("r2", 1), ("phi1", 2 * n), ("phi2", 2 * n)))
        outs["combine"] = ca.Function(f"{prefix}_combine", [k1s, r2s, p1s, p2s],
                                      [etd2_combine(k1s, r2s, p1s, p2s)],
                                      ["k1", "r2", "phi1", "phi2"], ["k2"])
        outs["factors"] = etd_factors(n, step, f"{prefix}_factors")
        outs["factors_sub"] = etd_factors(n, step / CROSSING_SUBSTEPS, f"{prefix}_factors_sub")
        return {**outs, **({} if split else {"gates": pieces["gates"]}), "box": pieces["box"]}
    r, av, dv, bm = (ca.MX.sym(k, mm, w) for k, mm, w in
                     (("r", 2 * n, 1), ("a", n, 1), ("d", n, 1), ("B", n, n)))
    outs["solve"] = ca.Function(f"{prefix}_solve", [r, av, dv, bm],
                                [ca.vertcat(*plant_solve(r[:n], r[n:], av, dv, bm, c))],
                                ["r", "a", "d", "B"], ["k"])
    return {**outs, **pieces}


def generate_compiled(cl: ClosedLoop, plant: object, step: float,
                      method: str = "ros2") -> GeneratedModel:
    """C of the stage functions of `method` (`stage_functions`, formulated for generated C)
    and its loop `<prefix>_drive` (METHODS: templates/ros2_driver.c.j2 or etd2_driver.c.j2)
    as one translation unit. Needs the closed loop's dead-zone gates
    (`build.ClosedLoop.gates`, `rhs_still`); ETD2 evaluates its stages split where the
    closed loop offers it (`generate.rule_blocks`; else by the full rhs, as before)."""
    p, template = METHODS[method]
    lay = layout_of(cl)
    if not lay.gated:
        raise ValueError(f"the compiled {method} loop needs the closed loop's dead-zone gates")
    # ETD2 evaluates its stages split as the RK4 driver does, where the closed loop has it
    blocks = rule_blocks(cl, lay) if method == "etd2" else ()
    sl = stiff_loop(cl, plant, codegen=True, split=bool(blocks))
    funcs = stage_functions(sl, step, p, method, bool(blocks))
    options = GenerateOptions(prefix=p)
    body = casadi_source(funcs, options)
    sizes = work_sizes(body)
    specs = {k: with_c_work(function_spec(f), sizes) for k, f in funcs.items()}
    ci = options.casadi_int
    drive = stiff_driver_source(template, p, specs, lay, dependency_span(funcs["box"], lay.n_x),
                                blocks, etd2=method == "etd2", m=CROSSING_SUBSTEPS,
                                jump=repr(CROSSING_JUMP))
    cdef = "".join(
        f"int {p}_{k}(const double** arg, double** res, {ci}* iw, double* w, int mem);\n"
        for k in funcs
    ) + (
        f"{ci} {p}_drive_work_size(void);\n{ci} {p}_drive_iwork_size(void);\n"
        f"{ci} {p}_drive(double* x, double t0, double h, {ci} k0, {ci} n_steps, "
        f"const double* noise, {ci} n_noise, {ci} steps_per_noise, const double* p, "
        f"{ci} output_every, double* rec, double* tau_mean, double* tau_min, double* tau_max, "
        f"double* taus, double* box_max, double* work, {ci}* iwork);\n"
    )
    return GeneratedModel(prefix=p, source=body + drive, cdef=cdef,
                          functions=tuple(specs.values()), layout=lay, casadi_int=ci)


def compiled_stiff(cl: ClosedLoop, plant: object, step: float,
                   method: str = "ros2") -> CompiledModel:
    """`generate_compiled` compiled (simulation flags), once per closed loop, step and
    method in a process; the disk cache of `rmfc_codegen.compile` makes it once per
    machine."""
    per_loop = _COMPILED.setdefault(cl, {})
    key = (step, simulation_flags(), method)
    if key not in per_loop:
        per_loop[key] = load(generate_compiled(cl, plant, step, method), simulation_flags())
    return per_loop[key]


def run_compiled(cl: ClosedLoop, plant: object, plan: Plan, every_step: bool = False,
                 chunk_steps: int = COMPILED_CHUNK_STEPS, method: str = "ros2") -> TauRun:
    """`method` as generated C (`<prefix>_drive`), one cffi call per chunk of output
    periods (about `chunk_steps` steps); tau's statistics from each chunk's every-step tau
    (`run_plan.TauAccumulator`; the driver's own per-period mean, min and max are its
    check, tests/test_stiff.py)."""
    cm = compiled_stiff(cl, plant, plan.step, method)
    lib, p, n = cm.lib, METHODS[method][0], cl.config.n
    every = plan.output_every
    periods = plan.steps // every
    x = np.array(plan.x0, dtype=float)
    noise = np.ascontiguousarray(plan.noise, dtype=float)
    theta0 = np.ascontiguousarray(plan.theta0, dtype=float)
    rec = np.zeros((periods, 7 * n))
    mean, lo, hi = (np.zeros((periods, n)) for _ in range(3))
    per_call = max(1, chunk_steps // every)
    taus = np.zeros((per_call * every, n))
    box_max = np.array([float(cl.box_violation(x))])
    work = np.zeros(int(getattr(lib, f"{p}_drive_work_size")()))
    iwork = np.zeros(int(getattr(lib, f"{p}_drive_iwork_size")()), dtype=cm.int_dtype)
    ci = cm.model.casadi_int
    drive = getattr(lib, f"{p}_drive")
    acc = TauAccumulator(n, every, every_step)
    done = 0
    while done < periods:
        count = min(per_call, periods - done)
        k0 = done * every
        written = drive(
            cm.ptr(x), plan.t0, plan.step, k0, count * every, cm.ptr(noise), noise.shape[0],
            plan.steps_per_noise, cm.ptr(theta0), every, cm.ptr(rec[done:]),
            cm.ptr(mean[done:]), cm.ptr(lo[done:]), cm.ptr(hi[done:]), cm.ptr(taus),
            cm.ptr(box_max), cm.ptr(work), cm.ptr(iwork, f"{ci} *"),
        )
        if written != count:
            raise RuntimeError(f"{p}_drive failed at step {k0} (returned {written})")
        acc.add(taus[: count * every])
        done += count
    run = acc.run(rec.T.copy(), x, float(box_max[0]))
    return replace(run, tau_mean=mean.T.copy(), tau_min=lo.T.copy(), tau_max=hi.T.copy())
