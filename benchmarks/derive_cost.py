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

Second table (``--robots``, default on; needs example-robot-data): the URDF UR5 and Panda (to
panda_link8, fingers locked), the current form (`derive.recursive`: CRBA H, RNEA C qd) beside
the old one (`derive.derivation`: Jacobian H, Christoffel C qd) -- arithmetic operations
(CasADi SX instructions other than inputs, outputs and constants) and compiled time per call
(`Function.generate`, gcc -O3, timed by a small C harness in a separate translation unit),
and each form's derivation time from a clean cache. The Pinocchio columns are the issue's
measurement (#12 item 5: Pinocchio's algorithms through its C++ CasADi interface, which the
`pin` wheel does not expose to Python), quoted, not run here.
"""

from __future__ import annotations

import argparse
import math
import subprocess
import sys
import tempfile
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
from derive.derivation import derive as derive_christoffel  # noqa: E402
from derive.dynamics import casadi_functions  # noqa: E402
from derive.model import model_from_derivation  # noqa: E402
from derive.pinocchio_model import robots_dir  # noqa: E402
from derive.recursive import derive_recursive  # noqa: E402
from derive.urdf import read_urdf  # noqa: E402

# Issue #12 item 5's measurement of Pinocchio's algorithms generated through CasADi (UR5):
# operations and compiled microseconds per call (None: not given).
PINOCCHIO_UR5 = {"H": ("CRBA", 305, None), "Cqd": ("RNEA qdd=0, no gravity", 537, 0.14),
                 "g": ("RNEA gravity", 133, None), "forward": ("ABA", 1295, 0.25)}
KEYS = ("H", "Cqd", "g", "forward")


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


def arithmetic_ops(f: ca.Function) -> int:
    """Instructions of an SX Function that compute: all but inputs, outputs and constants."""
    skip = {ca.OP_INPUT, ca.OP_OUTPUT, ca.OP_CONST}
    return sum(f.instruction_id(k) not in skip for k in range(f.n_instructions()))


def form_functions(model: dict, prefix: str) -> dict[str, ca.Function]:
    """H, Cqd, g, forward of a model as the production builds them (`derive.dynamics.
    casadi_functions`: CasADi's cse on the outputs, forward by the LDL^T solve), each as an
    SX Function of (q, qd, tau) named <prefix>_<name> (the same instructions)."""
    n = model["n"]
    q, qd, tau = ca.SX.sym("q", n), ca.SX.sym("qd", n), ca.SX.sym("tau", n)
    inputs = [q, qd, tau]
    return {k: ca.Function(f"{prefix}_{k}", inputs, [f(*inputs[: f.n_in()])])
            for k, f in casadi_functions(model).items()}


HARNESS = r"""
#include <stdio.h>
#include <time.h>
typedef long long int casadi_int;
%(decls)s
static double now(void) {
  struct timespec t; clock_gettime(CLOCK_MONOTONIC, &t); return t.tv_sec + 1e-9 * t.tv_nsec;
}
int main(void) {
  static double q[64], qd[64], tau[64], out[4096], w[%(w)d]; static casadi_int iw[%(iw)d];
  const double* arg[3] = {q, qd, tau}; double* res[1] = {out}; double sink = 0;
  for (int i = 0; i < 64; i++) { q[i] = 0.1 * i - 0.3; qd[i] = 0.7 - 0.05 * i; tau[i] = 1; }
%(calls)s
  return sink == 12345.678;
}
"""
CALL = r"""  { double best = 1e9; for (int r = 0; r < 7; r++) { double t = now();
      for (int k = 0; k < %(reps)d; k++) { q[0] += 1e-9; %(name)s(arg, res, iw, w, 0);
        sink += out[0]; }
      t = now() - t; if (t < best) best = t; }
    printf("%(name)s %%.6f\n", best / %(reps)d * 1e6); }
"""


def compiled_us(functions: list[ca.Function], reps: int = 20000) -> dict[str, float]:
    """Per-call microseconds of each Function generated by CasADi and compiled by gcc -O3,
    called from a C loop in another translation unit (nothing inlined or hoisted)."""
    with tempfile.TemporaryDirectory() as tmp:
        gen = ca.CodeGenerator("funcs.c", {"with_header": False})
        for f in functions:
            gen.add(f)
        gen.generate(tmp + "/")
        decls = "\n".join(f"int {f.name()}(const double**, double**, casadi_int*, double*, int);"
                           for f in functions)
        calls = "".join(CALL % {"name": f.name(), "reps": reps} for f in functions)
        harness = HARNESS % {"decls": decls, "calls": calls,
                             "w": max(f.sz_w() for f in functions) + 1,
                             "iw": max(f.sz_iw() for f in functions) + 1}
        Path(tmp, "main.c").write_text(harness)
        subprocess.run(["gcc", "-O3", "-o", f"{tmp}/bench", f"{tmp}/funcs.c", f"{tmp}/main.c",
                        "-lm"], check=True, capture_output=True)
        text = subprocess.run([f"{tmp}/bench"], check=True, capture_output=True,
                              text=True).stdout
    return {name: float(value) for name, value in (line.split() for line in text.splitlines())}


def robot_arms() -> list[Arm]:
    robots = robots_dir()
    if robots is None:
        return []
    return [read_urdf(robots / "ur_description" / "urdf" / "ur5_robot.urdf").arm,
            read_urdf(robots / "panda_description" / "urdf" / "panda.urdf",
                      tip="panda_link8").arm]


def robot_rows(arm: Arm) -> dict:
    """Both forms of one arm: derivation seconds, then ops and compiled us per function."""
    out = {}
    for form, derive_fn in (("new", derive_recursive), ("old", derive_christoffel)):
        start = time.perf_counter()
        derivation = derive_fn(arm)
        seconds = time.perf_counter() - start
        functions = form_functions(model_from_derivation(derivation), form)
        times = compiled_us(list(functions.values()))
        out[form] = {"derive": seconds,
                     **{k: (arithmetic_ops(f), times[f.name()]) for k, f in functions.items()}}
    start = time.perf_counter()
    derive.derive_dynamics(arm, cache=False)
    out["new"]["derive_dynamics"] = time.perf_counter() - start
    return out


def print_robot_table(results: dict[str, dict]) -> None:
    print("\n| arm | function | new: ops | new: us | old: ops | old: us | old / new ops "
          "| Pinocchio via CasADi (issue, UR5): ops | us |")
    print("|---|---|---|---|---|---|---|---|---|")
    for name, r in results.items():
        for key in KEYS:
            (n_ops, n_us), (o_ops, o_us) = r["new"][key], r["old"][key]
            algo, p_ops, p_us = PINOCCHIO_UR5[key]
            pin = (f"{algo}: {p_ops} | {p_us if p_us is not None else '-'}" if "ur5" in name
                   else "- | -")
            print(f"| {name} | {key} | {n_ops} | {n_us:.3f} | {o_ops} | {o_us:.3f} | "
                  f"{o_ops / n_ops:.1f}x | {pin} |")
    print("\n| arm | derive, new form (s) | derive_dynamics, clean cache (s) "
          "| derive, old form (s) |")
    print("|---|---|---|---|")
    for name, r in results.items():
        print(f"| {name} | {r['new']['derive']:.2f} | {r['new']['derive_dynamics']:.2f} | "
              f"{r['old']['derive']:.2f} |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--max-planar", type=int, default=8)
    parser.add_argument("--naive-up-to", type=int, default=5,
                        help="run the naive-Lagrangian baseline for planar n <= this")
    parser.add_argument("--evals", type=int, default=2000)
    parser.add_argument("--robots", action=argparse.BooleanOptionalAction, default=True,
                        help="the URDF UR5 / Panda table, new vs old form, compiled")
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
    if args.robots:
        results = {}
        for arm in robot_arms():
            results[f"{arm.name} (URDF)"] = robot_rows(arm)
            print(f"  {arm.name}: done", flush=True)
        print_robot_table(results)


if __name__ == "__main__":
    main()
