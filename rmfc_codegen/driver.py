"""The generated C driver loop `<prefix>_drive`: classical RK4 of the closed loop over many
steps in C, noise held per noise period, decimated records and the largest box violation.

Owns the driver's arithmetic. Its RK4 sums are the VM backend's, operation for operation
(`simulate.rk4_step`: x + h/6 (((k1 + 2 k2) + 2 k3) + k4)). With the closed loop's dead-zone
gates (`build.ClosedLoop.gates`) the RK4 passes skip the spans of x whose gates are 0 (their
increments are exactly 0): it leaves out only additions of exact zeros.

How a stage is evaluated: with the closed loop's split
(`build.ClosedLoop.rule_memberships`, `rhs_sums`, `rule_blocks`; the default) as
`<prefix>_rule_memberships`, the firing strengths (their Kronecker products) and the rule
sums in C, the sums in `SUM_LANES` lanes, `<prefix>_rhs_sums` (the rest of xdot, the
adaptation's gains, the gates), then for each open gate one C loop over the joint's rules
that forms theta_dot (`laws.parameter_derivative` operation for operation) and the RK4 sums
with it, and the box violation in C. The sums' order is the only difference from the VM: the driver
agrees with it to rounding (1e-12 relative on a step; over a run, to the loop's own
sensitivity to one ulp), not bit for bit. Without the split: `<prefix>_gates` and
`<prefix>_rhs` / `<prefix>_rhs_still`, the VM's bits exactly.

The C text is the template `templates/driver.c.j2`; this module computes the numbers it
needs (work offsets, the spans outside the gated ones, the rule blocks' constants) and
renders it. The split stage's C (firing strengths, lane sums, rule-stage loops, box check)
is `templates/split_stage.c.j2` with its numbers from `split_context`, shared with the
stiff integrators' loops (`stiff_driver_source`: ETD2 evaluates its two stages with it).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import jinja2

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


# Lanes of the driver's rule sums: entry j of a sum goes to partial sum j % SUM_LANES, the
# partial sums are added in lane order at the end (a fixed order, the same bits from any C
# compiler). gcc vectorises the lanes; paper arm, 5 sums over 625 rules, -O2 -march=native:
# 0.89 us in index order (one chain of dependent adds per sum), 0.53 us with 8 lanes, 0.54 us
# with 16 (the 625 square roots of phi bound it then).
SUM_LANES = 8
# Operations per rule entry of the driver's C loops, for counting what it executes
# (benchmarks/closed_loop.py): the sums per firing strength (phi's m - m m, fmax, sqrt and
# its add) and per dot entry (a multiply and an add); the rate of one theta entry
# (`laws.parameter_derivative`: 4 for the raw rate, 11 for the projection).
SUM_OPS_PER_STRENGTH = 5  # (plus the firing strength's one product, `firing_products`)
SUM_OPS_PER_DOT_ENTRY = 2
RATE_OPS_PER_ENTRY = 15
# ... and per entry of x and step: the RK4 sums (x + h/2 k1, acc += 2 k, x + c k, x += h/6
# (acc + k4): 2 + 4 + 4 + 3), and the C box check's max and min per theta entry.
RK4_OPS_PER_ENTRY_STEP = 13
BOX_OPS_PER_ENTRY_STEP = 2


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


def sum_groups(blocks: Sequence, n: int) -> list[dict]:
    """Per distinct firing-strength vector (mu_start), what the driver forms: the vector
    from its memberships ((offset, count) per input, first slowest), then the sums over it:
    phi into sums[2n + i] of every joint i reading it, beta_i . mu into sums[i] and
    omega_i[:N] . mu into sums[n + i] (x offsets of beta_i, omega_i)."""
    groups: dict[int, dict] = {}
    for b in blocks:
        g = groups.setdefault(b.mu_start, {"mu": b.mu_start, "rules": b.rules, "phi": [],
                                           "dots": [], "memberships": list(b.memberships)})
        g["phi"].append(2 * n + b.joint)
        g["dots"].append((b.theta_start, b.joint))
        g["dots"].append((b.theta_start + b.rules, n + b.joint))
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
            "beta": box(*b.beta_box), "omega": box(*b.omega_box),
            "inv_eps": _c_float(1.0 / b.eps_theta),
            "bounds": [_c_float(v) for v in (*b.beta_box, *b.omega_box, *b.vartheta_box)]}


def split_context(specs: Mapping[str, FunctionSpec], blocks: Sequence, n: int,
                  base: int) -> tuple[dict, int]:
    """The template numbers of the split stage evaluation (templates/split_stage.c.j2, its
    work from offset `base`: memberships | mu | sums (3n) | Kronecker levels (2 x kron_tmp)),
    and the doubles it takes; shared by the RK4 driver and the ETD2 loop (rmfc_codegen.stiff).
    With no blocks: the names the templates read, empty (no split)."""
    if not blocks:
        return {"memb_off": 0, "mu_off": 0, "sums_off": 0, "kron_off": 0, "kron_tmp": 0,
                "memb_fn": "", "sums_fn": "", "lanes": SUM_LANES, "sum_groups": [],
                "rule_blocks": []}, 0
    n_memb = specs["rule_memberships"].nnz_out[0]
    n_mu = max(b.mu_start + b.rules for b in blocks)
    # the largest level before a rule base's last (the firing strengths' scratch)
    n_kron = max((_kron_levels(b.memberships)[-2] for b in blocks
                  if len(b.memberships) > 2), default=1)
    return {"memb_off": base, "mu_off": base + n_memb, "sums_off": base + n_memb + n_mu,
            "kron_off": base + n_memb + n_mu + 3 * n, "kron_tmp": n_kron,
            "memb_fn": specs["rule_memberships"].name, "sums_fn": specs["rhs_sums"].name,
            "lanes": SUM_LANES, "sum_groups": sum_groups(blocks, n),
            "rule_blocks": [_block_constants(b) for b in blocks]}, (
        n_memb + n_mu + 3 * n + 2 * n_kron)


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
    #         rest of xdot (n_rest; split: + gains (4n) + gates (n)) |
    #         split: memberships (n_memb) + mu (n_mu) + sums (3n) + Kronecker levels
    #         (2 n_kron) | CasADi's work (sz_w)]
    g_off = 3 * nx + 2 * n + ny
    sz_w = max([f.sz_w for f in used] + [1])
    n_r = n_rest + 5 * n if split else n_rest
    ctx, n_split = split_context(specs, blocks if split else (), n, g_off + 4 * n_g + n_r)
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
