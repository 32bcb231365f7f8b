"""Benchmark of the derive stage: SymPy derivation + CasADi/NumPy translation from a clean
cache, and evaluation time of the resulting CasADi functions, for planar n = 2..8 and the
shipped 6-DOF DH arm (``ur5_like``). Prints a markdown table.

    python3 benchmarks/derive_cost.py [--max-planar 8] [--naive-up-to 3] [--evals 2000]

Columns: derivation (SymPy, s), translation (CasADi SX Functions + NumPy source, s),
operations of the shared straight-line program, CasADi instructions of `forward`, and
per-evaluation time of `H`, `Cqd`, `g`, `forward` in the CasADi VM, measured over a
`Function.map` of many columns so Python call overhead is excluded. Baselines run in the
same process: the generated NumPy `forward_dynamics` called from Python (per call), and,
for small n, the same outputs by plain SymPy differentiation of whole expressions (no
bindings of intermediates) as a ratio to our derivation time.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

# Run as a script, this file's folder comes first on sys.path and its name would shadow the
# `derive` package; drop it before importing.
_HERE = Path(__file__).resolve().parent
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != _HERE]

import casadi as ca  # noqa: E402
import numpy as np  # noqa: E402
import sympy as sp  # noqa: E402

import derive  # noqa: E402
from derive import Arm, PlanarLink  # noqa: E402


def planar_arm(n: int) -> Arm:
    """n unit bars, com slightly off the link axis (so no term vanishes by symmetry)."""
    links = tuple(PlanarLink(length=1.0, mass=1.0 + 0.1 * i, com=(0.5, 0.02),
                             inertia=1.0 / 12, name=f"link{i + 1}") for i in range(n))
    return Arm(kind="planar", links=links, gravity=(0.0, -9.81, 0.0), name=f"planar_{n}")


def naive_lagrangian_seconds(arm: Arm) -> float:
    """Baseline: the same outputs (H, Christoffel C, g) from one explicit kinetic-energy
    expression, H_ij = d2T / dqd_i dqd_j, C from diff of H's entries, g = dV/dq -- SymPy
    diff on whole expressions, no bindings, no simplification."""
    start = time.perf_counter()
    n = arm.n
    q = [sp.Symbol(f"q{i}") for i in range(n)]
    qd = [sp.Symbol(f"qd{i}") for i in range(n)]
    x = y = phi = w = T = V = sp.Integer(0)
    vx0 = vy0 = sp.Integer(0)
    for i, link in enumerate(arm.links):
        phi, w = phi + q[i], w + qd[i]
        along, across = link.com
        c, s = sp.cos(phi), sp.sin(phi)
        px = x + along * c - across * s
        py = y + along * s + across * c
        vx = vx0 + (-along * s - across * c) * w
        vy = vy0 + (along * c - across * s) * w
        T += sp.Rational(1, 2) * (link.mass * (vx**2 + vy**2) + link.inertia * w**2)
        V += -link.mass * (arm.gravity[0] * px + arm.gravity[1] * py)
        x, y = x + link.length * c, y + link.length * s
        vx0, vy0 = vx0 - link.length * s * w, vy0 + link.length * c * w
    H = [[T.diff(qd[i]).diff(qd[j]) for j in range(n)] for i in range(n)]
    g = [V.diff(q[i]) for i in range(n)]
    dH = [[[H[i][j].diff(q[k]) for k in range(n)] for j in range(n)] for i in range(n)]
    C = [[sum(sp.Rational(1, 2) * (dH[k][j][i] + dH[k][i][j] - dH[i][j][k]) * qd[i]
              for i in range(n)) for j in range(n)] for k in range(n)]
    _ = (H, g, C)
    return time.perf_counter() - start


def eval_seconds(f: ca.Function, args: list[np.ndarray], evals: int) -> float:
    """Per-evaluation CPU time of f in the CasADi VM (map over `evals` columns)."""
    fm = f.map(evals)
    cols = [np.tile(a.reshape(-1, 1), (1, evals)) for a in args]
    best = math.inf
    for _ in range(3):
        start = time.perf_counter()
        fm(*cols)
        best = min(best, time.perf_counter() - start)
    return best / evals


def numpy_seconds(dyn: derive.Dynamics, q, qd, tau, calls: int = 300) -> float:
    best = math.inf
    for _ in range(3):
        start = time.perf_counter()
        for _ in range(calls):
            dyn.forward_dynamics(q, qd, tau)
        best = min(best, time.perf_counter() - start)
    return best / calls


def row(arm: Arm, evals: int, naive: bool) -> dict:
    start = time.perf_counter()
    dyn = derive.derive_dynamics(arm, cache=False)  # clean cache: derive from scratch
    total = time.perf_counter() - start
    rng = np.random.default_rng(0)
    q, qd, tau = (rng.uniform(-1, 1, arm.n) for _ in range(3))
    out = {
        "arm": arm.name, "n": arm.n, "derive": dyn.stats.derive_seconds,
        "translate": dyn.stats.translate_seconds, "total": total,
        "ops": dyn.stats.operations, "instr": dyn.stats.casadi_instructions["forward"],
        "H": eval_seconds(dyn.H, [q], evals), "Cqd": eval_seconds(dyn.Cqd, [q, qd], evals),
        "g": eval_seconds(dyn.g, [q], evals),
        "forward": eval_seconds(dyn.forward, [q, qd, tau], evals),
        "numpy": numpy_seconds(dyn, q, qd, tau),
        "naive": naive_lagrangian_seconds(arm) if naive else None,
    }
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--max-planar", type=int, default=8)
    parser.add_argument("--naive-up-to", type=int, default=5,
                        help="run the naive-Lagrangian baseline for planar n <= this")
    parser.add_argument("--evals", type=int, default=2000)
    args = parser.parse_args()
    arms = [planar_arm(n) for n in range(2, args.max_planar + 1)]
    arms.append(derive.shipped_arm("ur5_like"))
    rows = []
    for arm in arms:
        naive = arm.kind == "planar" and arm.n <= args.naive_up_to
        rows.append(row(arm, args.evals, naive))
        r = rows[-1]
        print(f"  {r['arm']}: {r['total']:.2f} s", flush=True)
    us = 1e6
    print()
    print("| arm | n | derive (s) | translate (s) | program ops | forward instr | H (us) "
          "| Cqd (us) | g (us) | forward (us) | NumPy forward (us) | naive Lagrangian (s) |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        naive = f"{r['naive']:.2f} ({r['naive'] / r['derive']:.0f}x)" if r["naive"] else "-"
        print(f"| {r['arm']} | {r['n']} | {r['derive']:.2f} | {r['translate']:.2f} | "
              f"{r['ops']} | {r['instr']} | {r['H'] * us:.2f} | {r['Cqd'] * us:.2f} | "
              f"{r['g'] * us:.2f} | {r['forward'] * us:.2f} | {r['numpy'] * us:.1f} | "
              f"{naive} |")
    planar = [r for r in rows if r["arm"].startswith("planar_")]
    if len(planar) >= 3:
        n = np.log([r["n"] for r in planar])
        for key, label in (("derive", "derivation time"), ("ops", "program operations"),
                           ("forward", "forward evaluation time")):
            slope = np.polyfit(n, np.log([r[key] for r in planar]), 1)[0]
            print(f"\nplanar: {label} grows like n^{slope:.1f}", end="")
        print()


if __name__ == "__main__":
    main()
