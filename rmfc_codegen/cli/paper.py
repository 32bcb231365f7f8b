"""`rmfc paper`: the paper's Section V (four scenarios, a table, Figs. 5-7).

Builds the experiments of `experiments.presets.paper_experiments`, runs them with the one
runner and writes them with the one writer.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from rmfc_codegen.cli.common import prepare_output_dir
from rmfc_codegen.config import paper_config
from rmfc_codegen.experiments import presets, runner, writer
from rmfc_codegen.experiments.experiment import CONTINUOUS_BACKENDS, check_experiment


def add_commands(sub: argparse._SubParsersAction) -> None:
    """Register `rmfc paper`."""
    p = sub.add_parser(
        "paper",
        help="reproduce the paper's Section V (four scenarios, table, figures)",
        description="The four simulations of the paper's Section V, with numbers and figures. "
        "Writes results.npz per scenario, summary.json, run.json and Figs. 5-7 into --out.",
    )
    p.add_argument("--out", required=True, help="output directory (created if missing)")
    p.add_argument("--horizon", type=float, default=presets.DEFAULT_HORIZON,
                   help="seconds (default 20)")
    p.add_argument("--step", type=float, default=presets.DEFAULT_STEP,
                   help=f"RK4 step in s (default {presets.DEFAULT_STEP:g}; must divide the "
                        "horizon and noise period)")
    p.add_argument("--seed", type=int, default=presets.DEFAULT_SEED, help="theta0 and noise seed")
    p.add_argument("--scenario", action="append", choices=presets.SCENARIOS,
                   help="run only this scenario (repeatable; default: all four)")
    p.add_argument("--backend", choices=CONTINUOUS_BACKENDS, default=None,
                   help="simulation backend (default: the fastest available, compiled "
                        "'driver' if a C compiler is there)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=paper_command)


def paper_command(args: argparse.Namespace) -> int:
    """Validate everything, then run, write, print the table."""
    experiments = presets.paper_experiments(
        tuple(args.scenario or presets.SCENARIOS), horizon=args.horizon, step=args.step,
        seed=args.seed, backend=args.backend)
    for e in experiments:
        check_experiment(e)
    out = prepare_output_dir(args.out)
    start = time.perf_counter()
    results = runner.run_all(experiments, progress=not args.quiet)
    first = experiments[0]
    meta = {**presets.describe(first), "backend": first.loop.backend or runner.default_backend(),
            "seconds": round(time.perf_counter() - start, 3), "config": repr(paper_config())}
    meta.pop("theta0")
    writer.write_results(out, results, meta)
    print(writer.format_table([r.summary for r in results]))
    print(f"written to {Path(args.out).resolve()}")
    return 0
