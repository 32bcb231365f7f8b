"""How the RMFC scales with the number of joints n and the rule base: prints a markdown table.

Arms: the first n links of the UR5-like DH arm (derive/arms/ur5_like.toml), n = 1..6, one
family so that only n changes. Rule bases: per-joint (N = K^2) for every n; the paper's full
grid (N = K^(2n)) for n <= 3 and the refusal beyond. For each row:

- derive: SymPy derivation, no cache (`derive_dynamics(arm, cache=False)`);
- generate / compile: C generation and gcc (cffi) into a fresh cache directory;
- rhs: compiled right-hand side per call, from the C RK4 driver (4 calls per step) over
  RHS_STEPS steps, best of REPEATS (it includes the driver's own per-step work);
- sim s / wall s: simulated seconds per wall-clock second of the driver at the step the
  arm's defaults choose (`design.default_step`), over SIM_SECONDS simulated (or at most
  MAX_STEPS steps).

    python benchmarks/scaling.py [--labels 5] [--max-n 6] [--no-grid3]

Times are wall-clock on this machine (2 cores, shared): +-20 %.
"""

from __future__ import annotations

import argparse
import math
import tempfile
import time
from pathlib import Path

import numpy as np

import derive
from derive.arm import arm_from_mapping, arm_to_mapping
from rmfc_codegen import build, design, simulate
from rmfc_codegen.experiments import setup as arm_setup

SIM_SECONDS = 1.0
MAX_STEPS = 4000  # the n = 3 grid takes ~1.5 ms a step: cap its run
RHS_STEPS = 2000
REPEATS = 3  # best of: the machine is shared


def ur5_prefix(n: int) -> derive.Arm:
    """The first n links of the UR5-like arm (its own masses and inertias)."""
    data = arm_to_mapping(derive.shipped_arm("ur5_like"))
    data["links"] = data["links"][:n]
    data["name"] = f"ur5_first{n}"
    return arm_from_mapping(data)


def driver_seconds(cl: object, x0: np.ndarray, theta0: np.ndarray, step: float,
                   steps: int) -> float:
    """Wall seconds of `steps` RK4 steps of the compiled driver (one output at the end)."""
    start = time.perf_counter()
    simulate.simulate(cl, x0, steps * step, step, theta0=theta0, backend="driver",
                      output_every=steps, progress=False)
    return time.perf_counter() - start


def measure(arm: derive.Arm, dyn: derive.Dynamics, derive_s: float, rule_base: str,
            labels: int, cache: Path) -> dict:
    """One row of the table."""
    setup = arm_setup.setup_for(arm, rule_base=rule_base, labels=labels, dynamics=dyn)
    made = arm_setup.generate_arm(setup, cache=cache)
    cl, rep = made.closed_loop, made.report
    theta0 = design.random_theta0_in_box(setup.config, 0)  # timing only: no least-squares fit
    x0 = build.initial_state(cl, theta0)
    driver_seconds(cl, x0, theta0, setup.step, 10)  # warm up (loads the library)
    steps = min(MAX_STEPS, int(round(SIM_SECONDS / setup.step)))
    rhs_steps = min(RHS_STEPS, steps)
    rhs = min(driver_seconds(cl, x0, theta0, setup.step, rhs_steps)
              for _ in range(REPEATS)) / (4 * rhs_steps)
    wall = min(driver_seconds(cl, x0, theta0, setup.step, steps) for _ in range(2))
    return {"n": arm.n, "rule base": rule_base, "K": labels, "N": rep["rules_per_joint"],
            "states": rep["states"], "derive": derive_s, "generate": rep["generate_seconds"],
            "compile": rep["compile_seconds"], "rhs": rhs, "step": setup.step,
            "speed": steps * setup.step / wall}


def refused_row(n: int, labels: int) -> dict:
    N = labels ** (2 * n)
    return {"n": n, "rule base": "grid", "K": labels, "N": N, "states": 4 * n + n * (2 * N + 1)
            + n, "refused": True}


def markdown(rows: list[dict]) -> str:
    head = ("| n | rule base | K | N per joint | closed-loop states | derive (s) | generate (s) "
            "| compile (s) | rhs (us/call) | step (s) | sim s / wall s |")
    lines = [head, "|" + "---|" * 11]
    for r in rows:
        if r.get("refused"):
            lines.append(f"| {r['n']} | {r['rule base']} | {r['K']} | {r['N']:,} | "
                         f"{r['states']:,} | - | refused: N = K^(2n), use per-joint | | | | |")
            continue
        lines.append(
            f"| {r['n']} | {r['rule base']} | {r['K']} | {r['N']:,} | {r['states']:,} | "
            f"{r['derive']:.2f} | {r['generate']:.2f} | {r['compile']:.2f} | "
            f"{r['rhs'] * 1e6:.1f} | {r['step']:g} | {r['speed']:.3g} |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--labels", type=int, default=design.DEFAULT_LABELS)
    parser.add_argument("--max-n", type=int, default=6)
    parser.add_argument("--no-grid3", action="store_true",
                        help="skip the n = 3 full grid (K^6 rules per joint)")
    args = parser.parse_args()
    if "driver" not in simulate.BACKENDS:
        raise SystemExit("the compiled driver backend is not available")
    rows = []
    with tempfile.TemporaryDirectory(prefix="rmfc-scaling-") as tmp:
        for n in range(1, args.max_n + 1):
            arm = ur5_prefix(n)
            start = time.perf_counter()
            dyn = derive.derive_dynamics(arm, cache=False)
            derive_s = time.perf_counter() - start
            rows.append(measure(arm, dyn, derive_s, "per-joint", args.labels, Path(tmp)))
            print(markdown(rows[-1:]).splitlines()[-1], flush=True)
            if n <= 2 or (n == 3 and not args.no_grid3):
                rows.append(measure(arm, dyn, derive_s, "grid", args.labels, Path(tmp)))
                print(markdown(rows[-1:]).splitlines()[-1], flush=True)
            elif 2 * n > design.MAX_GRID_INPUTS:
                rows.append(refused_row(n, args.labels))
    print()
    print(f"Arms: first n links of ur5_like; K = {args.labels} labels per input; "
          f"sim speed over min({SIM_SECONDS:g} s, {MAX_STEPS} steps) with the compiled driver.")
    print()
    print(markdown(rows))
    assert all(math.isfinite(r.get("speed", 0.0)) for r in rows)


if __name__ == "__main__":
    main()
