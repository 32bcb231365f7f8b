"""The generated C driver loop `<prefix>_drive`: classical RK4 of the closed loop over many
steps in C, noise held per noise period, decimated records and the largest box violation.

Owns the driver's arithmetic. Its RK4 sums are the VM backend's, operation for operation
(`simulate.rk4_step`: x + h/6 (((k1 + 2 k2) + 2 k3) + k4)). With the closed loop's dead-zone
gates (`build.ClosedLoop.gates`) the RK4 passes skip the spans of x whose gates are 0 (their
increments are exactly 0): it leaves out only additions of exact zeros.

How a stage is evaluated: with the closed loop's split
(`build.ClosedLoop.rule_memberships`, `rhs_sums`, `rule_blocks`; the default) as
`<prefix>_rule_memberships`, then in C the rule sums (the dots over the product R of the
memberships of all inputs but the first, in `SUM_LANES` lanes, and phi without a square root
per rule, `PHI_SPLIT`), `<prefix>_rhs_sums` (the rest of xdot, the adaptation's gains, the
gates, tau and ghat for the records), then for each open gate the firing strengths and one C
loop over the joint's rules that forms theta_dot (`laws.parameter_derivative` operation for
operation, the projection left out where it is provably inactive, `RAW_SLACK`) and the RK4
sums with it; a beta part provably inside its box goes through the step in closed form
instead (`LINEAR_STAGES`); the box violation in C. The sums' order and phi's form are the
only differences from the VM: the driver agrees with it to rounding (1e-12 relative on a
step; over a run, to the loop's own sensitivity to one ulp), not bit for bit. Without the
split: `<prefix>_gates` and `<prefix>_rhs` / `<prefix>_rhs_still`, the VM's bits exactly.

The C text is the template `templates/driver.c.j2`; this module computes the numbers it
needs (work offsets, the spans outside the gated ones, the rule blocks' constants) and
renders it. The split stage's C (firing strengths, lane sums, rule-stage loops, box check)
is `templates/split_stage.c.j2` with its numbers from `split_context`, shared with the
stiff integrators' loops (`stiff_driver_source`: ETD2 evaluates its two stages with it);
the RK4 driver's shortcuts over theta are `templates/stage_shortcuts.c.j2`.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import jinja2
import mpmath
import numpy as np

from rmfc_codegen.c_model import FunctionSpec, Layout

# The C templates (templates/*.c.j2) of the generated loops, this module's and ROS2's.
TEMPLATES = jinja2.Environment(
    loader=jinja2.FileSystemLoader(Path(__file__).parent / "templates"),
    autoescape=False,  # C, not HTML
    undefined=jinja2.StrictUndefined,
    keep_trailing_newline=True,
    trim_blocks=True,
    lstrip_blocks=True,
)


# Lanes of the driver's rule sums: entry j of a block of a dot goes to partial sum
# j % SUM_LANES, the partial sums are added in lane order (a fixed order, the same bits from
# any C compiler). In index order a sum is one chain of dependent adds; gcc vectorises the
# lanes, 8 of them two AVX2 vectors per dot, which with four dots still fit the registers.
SUM_LANES = 8
# phi = sum_j sqrt(mu_j (1 - mu_j)) (eq. 15) without a square root per rule (625 square roots
# an evaluation bound the rule sums before). For mu_j <= PHI_SPLIT, sqrt(1 - mu_j) is
# the polynomial p of degree PHI_DEGREE (`phi_polynomial`, within 4e-17 of it there), and as
# mu_j is the product of one membership A_k per input over a full grid of rules, sum_j
# sqrt(mu_j) p(mu_j) = sum_d c_d prod_k (sum_l sqrt(A_kl) A_kl^d): a few hundred operations
# over the memberships, whatever the number of rules. A rule past PHI_SPLIT has every
# membership past it (each is <= 1; on the paper's grid, centres 0.8 or more apart, at most 2
# labels per input are past 1/8, so at most 16 rules), so the C finds those by nested loops
# over the labels past it and swaps their polynomial term for the square root. phi equals the
# sum of square roots to about 1e-15 relative. (1/4 needs degree 12, 1/16 degree 7 but up to
# 3 labels per input.)
PHI_SPLIT = 0.125
PHI_DEGREE = 9
# Digits of the arithmetic that fits the polynomial (mpmath: the same coefficients, bit for
# bit, on every machine, so the same C).
PHI_FIT_DIGITS = 40
# The projection's shortcut in the RK4 driver: at a stage state where every entry of a box
# part (a joint's beta or omega) is strictly inside its box, the projection's factor is 0 and
# theta_dot is the raw rate (4 operations an entry instead of 15, the same bits). The driver
# proves it from x's extremes in each part (from the box check) and a bound on how far the
# stage state moved from x (|c| (|a| + |b| (reach + spread)) per RK4 stage), with RAW_SLACK
# of relative slack for the rounding of those bounds and of x + c d (1e-15 would do).
RAW_SLACK = 1e-9
# Linear stages: while a joint's beta part is provably inside its box, its rate is linear in
# theta, m a - b (theta - theta0), so every RK4 stage state of that part is theta_n + alpha_k
# (theta_n - theta0) + sum_i gamma_ki mu_i, scalars alpha, gamma from the stages' gains and
# the stages' firing strengths mu_i. The driver then keeps those scalars instead of the
# part's stage states and RK4 sums: its rule sums at a stage follow from theta_n . mu_k,
# theta0 . mu_k and mu_i . mu_k, and one pass at the step's end writes theta_{n+1}. That
# removes the part's four passes a step over x, xs, acc (the adapting regime is bound by
# those). The same arithmetic to rounding; False: the stage-by-stage passes.
LINEAR_STAGES = True
# Operations per rule entry of the driver's C loops, for counting what it executes
# (benchmarks/closed_loop.py): per dot entry a multiply and an add (one fused multiply-add
# with FP_FAST_FMA; phi's are `phi_operations`, per rule base); the rate of one theta entry
# (`laws.parameter_derivative`: 4 for the raw rate, 11 for the projection).
SUM_OPS_PER_DOT_ENTRY = 2
RATE_OPS_PER_ENTRY = 15
# ... and per entry of x and step: the RK4 sums (x + h/2 k1, acc += 2 k, x + c k, x += h/6
# (acc + k4): 2 + 4 + 4 + 3); per beta entry in linear stages and step, the dots of stages
# 2-4 (2 + 3 + 4 of them, 2 each) and the step's end (u = x - p, fu u, 4 weighted mu and the
# sum: 12); the C box check's max, min and finiteness sum per theta entry.
RK4_OPS_PER_ENTRY_STEP = 13
LINEAR_OPS_PER_ENTRY_STEP = 2 * (2 + 3 + 4) + 12
BOX_OPS_PER_ENTRY_STEP = 4


def _kron_levels(memberships: Sequence[tuple[int, int]]) -> list[int]:
    """Sizes of the partial Kronecker products of one rule base (5, 25, 125, 625)."""
    sizes = [memberships[0][1]]
    for _, count in memberships[1:]:
        sizes.append(sizes[-1] * count)
    return sizes


def firing_products(memberships: Sequence[tuple[int, int]]) -> int:
    """Products the driver forms for one firing-strength vector: one per entry of each
    partial Kronecker product after the first input's (25 + 125 + 625 for 4 x 5 labels)."""
    return sum(_kron_levels(memberships)[1:])


def phi_operations(memberships: Sequence[tuple[int, int]]) -> int:
    """Operations of phi over one rule base (templates/split_stage.c.j2): a square root per
    membership, per membership and power an add and a multiply, per input after the first and
    power a product, the polynomial's sum. Not counted: the few rules past PHI_SPLIT, whose
    terms are swapped for their square roots (on the paper's grid at most 16)."""
    labels = sum(c for _, c in memberships)
    terms = PHI_DEGREE + 1
    return labels + 2 * labels * terms + (len(memberships) - 1) * terms + 2 * terms


def phi_polynomial(split: float = PHI_SPLIT, degree: int = PHI_DEGREE) -> list[float]:
    """Coefficients c_0, c_1, ... of the polynomial p with p(x) ~ sqrt(1 - x) on [0, split]
    (phi's factor, eq. 15): mpmath's Chebyshev fit at PHI_FIT_DIGITS digits, rounded to
    doubles."""
    with mpmath.workdps(PHI_FIT_DIGITS):
        coeffs = mpmath.chebyfit(lambda x: mpmath.sqrt(1 - x), [0, mpmath.mpf(split)],
                                 degree + 1)
    return [float(c) for c in reversed(coeffs)]


def sum_groups(blocks: Sequence, n: int) -> list[dict]:
    """Per distinct firing-strength vector (mu_start), what the driver forms: the vector
    from its memberships ((offset, count) per input, first slowest), then the sums over it:
    phi into sums[2n + i] of every joint i reading it, beta_i . mu into sums[i] and
    omega_i[:N] . mu into sums[n + i] (x offsets of beta_i, omega_i, with the index of the
    pointer each is read through: 2 k and 2 k + 1 for block k);
    the inputs' strides in the rule index; where its product R over the inputs after the
    first (s entries) sits in the driver's R vector (rr)."""
    groups: dict[int, dict] = {}
    rr = 0
    for k, b in enumerate(blocks):
        counts = [c for _, c in b.memberships]
        strides = [int(np.prod(counts[i + 1:])) for i in range(len(counts))]  # first slowest
        if b.mu_start not in groups:
            groups[b.mu_start] = {"mu": b.mu_start, "rules": b.rules, "phi": [], "dots": [],
                                  "memberships": list(b.memberships), "strides": strides,
                                  "rr": rr, "s": b.rules // counts[0]}
            rr += b.rules // counts[0]
        g = groups[b.mu_start]
        g["phi"].append(2 * n + b.joint)
        g["dots"].append((b.theta_start, b.joint, 2 * k))
        g["dots"].append((b.theta_start + b.rules, n + b.joint, 2 * k + 1))
    return [groups[k] for k in sorted(groups)]


def _c_float(v: float) -> str:
    """A double literal that reads back as exactly v (repr is the shortest round trip);
    C99's INFINITY for an unbounded box."""
    v = float(v)
    if v in (float("inf"), float("-inf")):
        return "INFINITY" if v > 0 else "-INFINITY"
    text = repr(v)
    return text if any(c in text for c in ".e") else text + ".0"


def _block_constants(b: object) -> dict:
    """Where joint b.joint's rules sit and its two boxes as (mid, half), 1/eps_theta, computed
    as `laws.projection` does (the same doubles)."""
    def box(lower: float, upper: float) -> tuple[str, str]:
        return _c_float((upper + lower) / 2.0), _c_float((upper - lower) / 2.0)

    return {"a": b.theta_start, "pa": b.p_start, "mu": b.mu_start, "rules": b.rules,
            "joint": b.joint,
            "beta": box(*b.beta_box), "omega": box(*b.omega_box),
            "inv_eps": _c_float(1.0 / b.eps_theta),
            "bounds": [_c_float(v) for v in (*b.beta_box, *b.omega_box, *b.vartheta_box)]}


def split_context(specs: Mapping[str, FunctionSpec], blocks: Sequence, n: int,
                  base: int, mu_copies: int = 1) -> tuple[dict, int]:
    """The template numbers of the split stage evaluation (templates/split_stage.c.j2, its
    work from offset `base`: memberships | mu (mu_copies of it: the RK4 driver keeps each
    stage's) | sums (3n) | Kronecker levels (2 x kron_tmp) and R (n_rr), `sum_groups`), and
    the doubles it takes; shared by the RK4 driver and the ETD2 loop (rmfc_codegen.stiff).
    With no blocks: the names the templates read, empty (no split)."""
    phi = {"phi_split": _c_float(PHI_SPLIT), "phi_poly": [_c_float(c) for c in phi_polynomial()]}
    if not blocks:
        return {"memb_off": 0, "mu_off": 0, "sums_off": 0, "kron_off": 0, "kron_tmp": 0,
                "n_mu": 0, "n_memb": 0, "rr_off": 0, "memb_fn": "", "sums_fn": "",
                "lanes": SUM_LANES,
                "sum_groups": [], "rule_blocks": [], **phi}, 0
    n_memb = specs["rule_memberships"].nnz_out[0]
    n_mu = max(b.mu_start + b.rules for b in blocks)
    # the largest level before R, a rule base's product over its inputs after the first
    # (the firing strengths' scratch)
    n_kron = max((_kron_levels(b.memberships[1:])[-2] for b in blocks
                  if len(b.memberships) > 3), default=1)
    groups = sum_groups(blocks, n)
    n_rr = sum(g["s"] for g in groups)
    n_mus = mu_copies * n_mu
    return {"memb_off": base, "mu_off": base + n_memb, "sums_off": base + n_memb + n_mus,
            "kron_off": base + n_memb + n_mus + 3 * n, "kron_tmp": n_kron,
            "n_mu": n_mu, "n_memb": n_memb,
            "memb_fn": specs["rule_memberships"].name, "sums_fn": specs["rhs_sums"].name,
            "lanes": SUM_LANES, "sum_groups": groups, "rr_off": 2 * n_kron,
            "rule_blocks": [_block_constants(b) for b in blocks], **phi}, (
        n_memb + n_mus + 3 * n + 2 * n_kron + n_rr)


def complement(spans: tuple[tuple[int, int], ...], n_x: int) -> list[tuple[int, int]]:
    """The ranges of [0, n_x) outside the given ordered, disjoint spans."""
    out, last = [], 0
    for a, b in spans:
        if a > last:
            out.append((last, a))
        last = b
    if last < n_x:
        out.append((last, n_x))
    return out


def rest_copies(rest: Sequence[tuple[int, int]]) -> list[tuple[int, int, int]]:
    """(start, stop, offset) per range of x outside the gated spans: rhs_still's output
    (and rhs_sums' first part) is the rest of xdot in order, entry i of x at r[offset + i]."""
    out, pos = [], 0
    for a, b in rest:
        out.append((a, b, pos - a))
        pos += b - a
    return out


def driver_source(
    prefix: str, specs: Mapping[str, FunctionSpec], lay: Layout, blocks: Sequence = ()
) -> str:
    """C of the fixed-step driver `<prefix>_drive`; its comment block documents the call.
    `lay.box_reads` is the span of x that `<prefix>_box` depends on.

    With a gates function (`lay.gated`), each stage also evaluates `<prefix>_gates` and the
    RK4 passes skip the spans whose gates are 0: their increments are exactly 0, so x there
    is unchanged either way (the same values as the full passes, up to the sign of a zero).

    With `blocks` (`build.RuleBlock`, one per gated span; specs "rule_memberships" and
    "rhs_sums"), each stage is split instead: `<prefix>_rule_memberships`, the firing
    strengths and the rule sums in C (`SUM_LANES` lanes), `<prefix>_rhs_sums` (the rest
    of xdot, the adaptation's gains and the gates),
    then for each open gate one C loop over the joint's rules (`laws.parameter_derivative`
    operation for operation). Only the sums' order differs from rhs: they agree to
    rounding (about 1e-15 relative), not bit for bit."""
    rhs, out, box = specs["rhs"], specs["outputs"], specs["box"]
    rec = specs.get("tau_ghat", out)  # what a record calls: [tau; ghat] (or all of outputs)
    gates = specs.get("gates") if lay.gated else None
    still = specs.get("rhs_still") if lay.gated else None
    split = bool(blocks) and gates is not None
    used = [rhs, out, box, rec] + ([gates, still] if gates else [])
    if split:
        used += [specs["rule_memberships"], specs["rhs_sums"]]
    lo, hi = lay.box_reads
    n, nx, ny = lay.n, lay.n_x, lay.n_y
    spans = lay.gated if gates else ()
    n_g = len(spans)
    rest = complement(spans, nx)  # all of x without gates
    n_rest = nx - sum(b - a for a, b in spans) if gates else 0  # rhs_still's output
    # work = [acc (nx) | xs (nx) | k (nx) | zero noise (2n) | y (ny) | gates (4 n_g) |
    #         rest of xdot (n_rest; split: + gains (4n) + gates (n) + tau, ghat (2n)) |
    #         split: memberships (n_memb) + mu (n_mu) + sums (3n) + Kronecker levels
    #         (2 n_kron) | CasADi's work (sz_w)]
    g_off = 3 * nx + 2 * n + ny
    sz_w = max([f.sz_w for f in used] + [1])
    n_r = n_rest + 7 * n if split else n_rest  # split: + gains (4n), gates (n), tau, ghat
    ctx, n_split = split_context(specs, blocks if split else (), n, g_off + 4 * n_g + n_r,
                                 mu_copies=4 if LINEAR_STAGES else 1)
    extra = n_r - n_rest + n_split
    still_copies = rest_copies(rest)
    sources = [("x", lay.q[0]), ("x", lay.qd[0]), ("x", lay.qM[0]), ("x", lay.qdM[0]),
               ("x", lay.vartheta[0]), ("y", 0), ("y", n)]  # RECORD_FIELDS
    return TEMPLATES.get_template("driver.c.j2").render(
        P=prefix,
        n=n,
        n_nz=2 * n,
        nx=nx,
        n_p=lay.n_p,
        width=lay.record_width,
        n_work=g_off + 4 * n_g + n_rest + extra + sz_w,
        w_off=g_off + 4 * n_g + n_rest + extra,
        split=split,
        **ctx,
        gain_at=n_rest,
        gate_at=n_rest + 4 * n,
        tau_at=n_rest + 5 * n,
        raw_slack=_c_float(RAW_SLACK),
        linear=LINEAR_STAGES,
        # each stage's firing strengths in their own copy (linear stages read all four)
        mu_step=ctx["n_mu"] if LINEAR_STAGES else 0,
        vt=lay.vartheta[0],
        g_off=g_off,
        sz_arg=max(f.sz_arg for f in used),
        sz_res=max(f.sz_res for f in used),
        sz_iw=max([f.sz_iw for f in used] + [1]),
        record_fn=rec.name,
        copies=[(j * n, src, off) for j, (src, off) in enumerate(sources)],
        gated=gates is not None,
        n_g=n_g,
        rhs_fn=rhs.name if gates else f"{prefix}_rhs",
        gates_fn=gates.name if gates else "",
        still_fn=still.name if gates else "",
        spans=[(j, a, b) for j, (a, b) in enumerate(spans)],
        rest=rest,
        still_copies=still_copies,
        lo=lo,
        hi=hi,
        # the box reads x[lo:hi]: it changed if a gated span moved or an increment elsewhere
        # in [lo, hi) is not 0
        box_rest=[(max(a, lo), min(b, hi)) for a, b in rest if max(a, lo) < min(b, hi)],
    )


def stiff_driver_source(template: str, prefix: str, specs: Mapping[str, FunctionSpec],
                        lay: Layout, box_reads: tuple[int, int], blocks: Sequence = (), *,
                        etd2: bool, m: int, jump: str) -> str:
    """C of the loop `<prefix>_drive` of a stiff integrator (rmfc_codegen.stiff: ROS2's
    templates/ros2_driver.c.j2, ETD2's etd2_driver.c.j2; their comments give the work
    layout) from its stage functions' specs. ETD2 with `blocks` (`build.RuleBlock`; specs
    "rule_memberships", "k1_sums", "rhs2_sums") evaluates its stages split, with the RK4
    driver's C (templates/split_stage.c.j2, `split_context`). m, jump: ETD2's crossing
    substeps and threshold."""
    n, nx = lay.n, lay.n_x
    spans = lay.gated
    rest = complement(spans, nx)
    n_rest = nx - sum(b - a for a, b in spans)
    still_copies = rest_copies(rest)
    lo, hi = box_reads
    split = bool(blocks)
    n_r = n_rest + 5 * n if split else n_rest  # split: + gains (4n) + gates (n)
    # ETD2's step work (after the loop's 6n): f0, f1, xs | r | k1, r2, k2 | a, d, v0, v1 | B
    # | phi1, phi2 | g0, g1 | the split's | CasADi's
    base = 3 * nx + n_r + 2 * len(spans) + 10 * n + 9 * n * n
    view = dict(specs, rhs_sums=specs.get("k1_sums"))
    ctx, n_split = split_context(view, blocks, n, base)
    w_step = base + n_split
    w_off = 6 * n + w_step if etd2 else 3 * nx + n_rest + 2 * len(spans) + 12 * n + n * n
    return TEMPLATES.get_template(template).render(
        P=prefix, n=n, nx=nx, n_nz=2 * n, n_p=lay.n_p, vt=lay.vartheta[0], n_rest=n_rest,
        n_r=n_r, n_g=len(spans), n_work=w_off + max(f.sz_w for f in specs.values()),
        sz_arg=max(f.sz_arg for f in specs.values()),
        sz_res=max(f.sz_res for f in specs.values()),
        sz_iw=max([f.sz_iw for f in specs.values()] + [1]),
        spans=[(j, a, b) for j, (a, b) in enumerate(spans)], still_copies=still_copies,
        rest_np=[(max(a, 2 * n), b) for a, b in rest if b > 2 * n], lo=lo, hi=hi,
        box_rest=[(max(a, lo), min(b, hi)) for a, b in rest if max(a, lo) < min(b, hi)],
        m=m, jump=jump, w_box=w_step, split=split, split_base=base, split_end=w_step,
        gain_at=n_rest, gate_at=n_rest + 4 * n, **ctx,
    )
