"""The generated C driver loop `<prefix>_drive`: classical RK4 of the closed loop over many
steps in C, noise held per noise period, decimated records and the largest box violation.

Owns the driver's arithmetic, which is the VM backend's operation for operation
(`simulate.rk4_step`: x + h/6 (((k1 + 2 k2) + 2 k3) + k4)), so the two agree bit for bit.
With the closed loop's dead-zone gates (`build.ClosedLoop.gates`) each stage also evaluates
`<prefix>_gates` and the RK4 passes skip the spans of x whose gates are 0 (their increments
are exactly 0): it leaves out only additions of exact zeros.

The C text is the template `templates/driver.c.j2`; this module computes the numbers it
needs (work offsets, the spans outside the gated ones) and renders it.
"""

from __future__ import annotations

from collections.abc import Mapping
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
    n, nx, ny = lay.n, lay.n_x, lay.n_y
    spans = lay.gated if gates else ()
    n_g = len(spans)
    rest = complement(spans, nx)  # all of x without gates
    n_rest = nx - sum(b - a for a, b in spans) if gates else 0  # rhs_still's output
    # work = [acc (nx) | xs (nx) | k (nx) | zero noise (2n) | y (ny) | gates (4 n_g) |
    #         rest of xdot (n_rest) | CasADi's work (sz_w)]
    g_off = 3 * nx + 2 * n + ny
    sz_w = max([f.sz_w for f in used] + [1])
    # rhs_still's output is the rest of xdot in order: entry i of x is r[i - a + pos]
    still_copies, pos = [], 0
    for a, b in rest:
        still_copies.append((a, b, pos - a))
        pos += b - a
    sources = [("x", lay.q[0]), ("x", lay.qd[0]), ("x", lay.qM[0]), ("x", lay.qdM[0]),
               ("x", lay.vartheta[0]), ("y", 0), ("y", n)]  # RECORD_FIELDS
    return TEMPLATES.get_template("driver.c.j2").render(
        P=prefix,
        n=n,
        n_nz=2 * n,
        nx=nx,
        n_p=lay.n_p,
        width=lay.record_width,
        n_work=g_off + 4 * n_g + n_rest + sz_w,
        w_off=g_off + 4 * n_g + n_rest,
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
