"""Generation and compile time against the rule count, from a clean cache.

    python3 benchmarks/codegen_scaling.py

For the n = 2 paper arm (grid N = 625) and the shipped planar 3-link arm (grid N = 15 625,
~94 000 states), and both rule bases: build the closed loop, generate C, compile it with cffi
into an empty temporary cache (default flags and the simulation flags), and print the times
and the source size. The last line is one JSON object. Targets: n = 3 grid under 60 s,
n = 2 grid under 10 s.
"""

from __future__ import annotations

import json
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).parent.resolve()]

import derive  # noqa: E402
from rmfc_codegen import compile as cc  # noqa: E402
from rmfc_codegen.build import build_closed_loop  # noqa: E402
from rmfc_codegen.config import paper_config_for_joints  # noqa: E402
from rmfc_codegen.generate import generate  # noqa: E402


def main() -> dict:
    arms = {2: derive.paper_arm(), 3: derive.shipped_arm("planar_3link")}
    rows = {}
    for n in (2, 3):
        plant = derive.derive_dynamics(arms[n])
        for rule_base in ("grid", "per-joint"):
            for flags_name, flags in (("default", cc.DEFAULT_FLAGS), ("fast", cc.FAST_FLAGS)):
                with tempfile.TemporaryDirectory() as tmp:
                    os.environ[cc.CACHE_ENV] = tmp
                    t0 = time.perf_counter()
                    cl = build_closed_loop(paper_config_for_joints(n, rule_base), plant)
                    t1 = time.perf_counter()
                    model = generate(cl)
                    t2 = time.perf_counter()
                    cc.load(model, flags)
                    t3 = time.perf_counter()
                key = f"n{n}_{rule_base}_{flags_name}"
                rows[key] = {
                    "n_x": cl.n_x, "rules": cl.controller.rules, "build_s": t1 - t0,
                    "generate_s": t2 - t1, "compile_s": t3 - t2, "total_s": t3 - t0,
                    "source_kB": len(model.source) / 1e3,
                }
                r = rows[key]
                print(f"n = {n} {rule_base:9s} {flags_name:7s} N = {r['rules']:6d} "
                      f"n_x = {r['n_x']:6d}: build {r['build_s']:.2f} s, generate "
                      f"{r['generate_s']:.2f} s, compile {r['compile_s']:.2f} s, total "
                      f"{r['total_s']:.2f} s, source {r['source_kB']:.0f} kB", flush=True)
    print(json.dumps(rows))
    return rows


if __name__ == "__main__":
    main()
