"""`rmfc paper`: the paper's Section V (four scenarios, a table, Figs. 5-7).

Builds the experiments of `experiments.presets.paper_experiments`, runs them with the one
runner and writes them with the one writer.
"""

from __future__ import annotations

import argparse
import time

from rmfc_codegen.cli.common import (
    add_force_argument,
    announce_backend,
    claim_output_dir,
    float_argument,
)
from rmfc_codegen.config import paper_config
from rmfc_codegen.experiments import presets, runner, step_study, writer
from rmfc_codegen.experiments.experiment import (
    CONTINUOUS_BACKENDS,
    CONTINUOUS_METHODS,
    check_experiment,
)


def add_commands(sub: argparse._SubParsersAction) -> None:
    """Register `rmfc paper`."""
    p = sub.add_parser(
        "paper",
        help="reproduce the paper's Section V (four scenarios, table, figures)",
        description="The four simulations of the paper's Section V, with numbers and figures. "
        "Writes results.npz per scenario, summary.json, run.json and Figs. 5-7 into --out.",
    )
    p.add_argument("--out", required=True, help="output directory (created if missing)")
    p.add_argument("--horizon", type=float_argument, default=None,
                   help=f"seconds (default {presets.DEFAULT_HORIZON:g}; with --step-study "
                        f"{step_study.STUDY_HORIZON:g})")
    p.add_argument("--step", type=float_argument, default=presets.CONVERGED_STEP,
                   help=f"integration step in s (default {presets.CONVERGED_STEP:g}, "
                        "converged: docs/step-study.md; must divide the horizon and noise "
                        "period)")
    p.add_argument("--method", choices=CONTINUOUS_METHODS, default=presets.CONVERGED_METHOD,
                   help=f"integrator (default {presets.CONVERGED_METHOD}; ros2: linearly "
                        "implicit in the tanh layer; etd2: exponential in it, converged at "
                        "1/64 ms, docs/exponential-layer.md)")
    p.add_argument("--step-study", action="store_true",
                   help="instead of the paper's run: the scenarios at --step, --step/2, "
                        "--step/4 and each figure's change when the step is halved "
                        "(docs/step-study.md); writes step-study.md into --out")
    p.add_argument("--seed", type=int, default=presets.DEFAULT_SEED, help="theta0 and noise seed")
    p.add_argument("--scenario", action="append", choices=presets.SCENARIOS,
                   help="run only this scenario (repeatable; default: all four)")
    p.add_argument("--backend", choices=CONTINUOUS_BACKENDS, default=None,
                   help="simulation backend (default: the fastest available, compiled "
                        "'driver' if a C compiler is there)")
    p.add_argument("--jobs", type=int, default=None, metavar="N",
                   help="scenarios run in N processes at once (default: one per core; the "
                        "results are the same bytes as with --jobs 1)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    add_force_argument(p)
    p.set_defaults(func=paper_command)


def paper_command(args: argparse.Namespace) -> int:
    """Validate everything, then run, write, print the table (or the step study)."""
    study = args.step_study
    horizon = args.horizon if args.horizon is not None else (
        step_study.STUDY_HORIZON if study else presets.DEFAULT_HORIZON)
    scenarios = tuple(args.scenario or presets.SCENARIOS)
    steps = [args.step / 2**k for k in range(step_study.STUDY_HALVINGS + 1)] if study else [
        args.step]
    experiments = [e for h in steps for e in presets.paper_experiments(
        scenarios, horizon=horizon, step=h, seed=args.seed, backend=args.backend,
        method=args.method)]
    for e in experiments:
        check_experiment(e)
    if study:
        return _study_command(args, scenarios, horizon)
    claim = claim_output_dir(args.out, "paper",
                             writer.planned_files([e.name for e in experiments]),
                             force=args.force, owned=writer.planned_files(presets.SCENARIOS))
    backend = announce_backend(args.backend)
    start = time.perf_counter()
    jobs = runner.default_jobs() if args.jobs is None else args.jobs
    results = runner.run_all(experiments, progress=not args.quiet, jobs=jobs)
    first = experiments[0]
    meta = {**presets.describe(first), "backend": backend,
            "seconds": round(time.perf_counter() - start, 3), "config": repr(paper_config())}
    meta.pop("theta0")
    claim.commit(writer.write_results(claim.path, results, meta))
    print(writer.format_table([r.summary for r in results], horizon=horizon))
    print(f"written to {claim.path.resolve()}")
    return 0


def _study_command(args: argparse.Namespace, scenarios: tuple[str, ...], horizon: float) -> int:
    """`rmfc paper --step-study`: run the study, write step-study.md, print it."""
    claim = claim_output_dir(args.out, "paper-step-study", ["step-study.md"], force=args.force,
                             owned=["step-study.md"])
    announce_backend(args.backend)
    runs = step_study.run_study(scenarios, step=args.step, method=args.method, horizon=horizon,
                                seed=args.seed, backend=args.backend, progress=not args.quiet)
    text = step_study.format_study(runs)
    command = (f"rmfc paper --step-study --method {args.method} --step {args.step:g} "
               f"--horizon {horizon:g} --seed {args.seed}")
    claim.commit([writer.write_text(claim.path / "step-study.md",
                                    f"Step study: `{command}`\n\n{text}\n")])
    print(text)
    print(f"written to {claim.path.resolve()}")
    return 0
