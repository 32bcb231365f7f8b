"""`rmfc campaign SPEC.toml --out DIR`: a Monte-Carlo campaign on Dask.

The spec is read and every run validated first (`experiments.campaign_spec`,
`experiments.campaign`); the runs go to a LocalCluster started here (one worker process per
core, or `--workers`) or to an existing cluster (`--scheduler`, which gets the compiled
models shipped: `experiments.campaign_ship`); each finished run is a Parquet row in DIR/rows
at once, and a rerun into the same DIR skips them (`experiments.campaign_engine`); at the end
DIR/results.parquet, summary.md, worst_runs.csv and the figures
(`experiments.campaign_report`). After Ctrl-C (exit code 130) the finished rows and
results.parquet are on disk and recorded as this command's, so a rerun without --force
resumes them. Dask and pyarrow are the optional `[campaign]` extra; without them the command
says so in one line.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import rmfc_codegen
from rmfc_codegen.cli.common import add_force_argument, claim_output_dir
from rmfc_codegen.errors import CampaignError, UserError
from rmfc_codegen.experiments import campaign
from rmfc_codegen.experiments.writer import write_text

try:  # the optional [campaign] extra
    from rmfc_codegen.experiments import campaign_engine
except ImportError as exc:  # pragma: no cover - exercised without the extra installed
    if exc.name and exc.name.split(".")[0] not in ("dask", "distributed", "pyarrow"):
        raise
    campaign_engine = None
from rmfc_codegen.experiments import campaign_report  # noqa: E402

NEEDS_EXTRA = "rmfc campaign needs the [campaign] extra: pip install 'rmfc-codegen[campaign]'"
PLANNED = ("results.parquet", "summary.md", "worst_runs.csv", "distributions.png",
           "campaign.json", "spec.toml")


def positive_int(text: str) -> int:
    """argparse type: an integer >= 1."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"{value} must be >= 1")
    return value


def add_commands(sub: argparse._SubParsersAction) -> None:
    """Register `rmfc campaign`."""
    p = sub.add_parser(
        "campaign", help="Monte-Carlo campaign of many runs over swept or sampled axes (Dask)",
        description="Run every run of a campaign spec (TOML: [campaign], [base], [axes]) on "
                    "Dask, one Parquet row per finished run; a rerun into the same folder "
                    "skips finished runs.")
    p.add_argument("spec", help="campaign spec (.toml); see examples/campaign_paper.toml")
    p.add_argument("--out", metavar="DIR", required=True,
                   help="campaign folder: rows/, results.parquet, summary.md, figures")
    p.add_argument("--scheduler", metavar="ADDRESS",
                   help="an existing Dask scheduler (tcp://host:8786) instead of a local "
                        "cluster")
    p.add_argument("--workers", type=positive_int,
                   help="worker processes of the local cluster (default: one per core)")
    p.add_argument("--max-runs", type=positive_int, metavar="N",
                   help="only the first N runs of the spec, in its order (a smoke run)")
    p.add_argument("--keep-trajectories", action="store_true",
                   help="also store each run's trajectory in DIR/trajectories/<key>.npz")
    p.add_argument("--retry-errors", action="store_true",
                   help="run again the runs whose row has status error or nonfinite")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    add_force_argument(p)
    p.set_defaults(func=campaign_command)


def engine_files(out: Path) -> list[Path]:
    """What the engine wrote into the campaign folder: results, rows, trajectories."""
    found = [out / campaign_engine.RESULTS] if (out / campaign_engine.RESULTS).is_file() else []
    found += sorted((out / campaign_engine.ROWS).glob("*.parquet"))
    return found + sorted((out / campaign_engine.TRAJECTORIES).glob("*.npz"))


def campaign_command(args: argparse.Namespace) -> int:
    """Validate, run, report; exit code 1 if a run of the campaign failed, else 0."""
    if campaign_engine is None:
        print(NEEDS_EXTRA, file=sys.stderr)  # one line, as an input error: exit code 2
        return 2
    if args.scheduler is not None and args.workers is not None:
        raise UserError("--workers: only for the local cluster, not with --scheduler")
    spec = campaign.load_spec(args.spec)
    runs = campaign.build_runs(spec, args.max_runs)
    if not runs:
        raise CampaignError(f"{args.spec}: the spec has no run")
    claim = claim_output_dir(args.out, "campaign", PLANNED, force=args.force)
    out = claim.path
    done = campaign_engine.finished_keys(out, args.retry_errors)
    engine = args.scheduler or f"local cluster, {args.workers or 'one worker per core'}"
    print(f"campaign {spec.name}: {len(runs)} runs, {sum(r.key in done for r in runs)} on disk "
          f"already; {engine}", file=sys.stderr, flush=True)
    try:
        outcome = campaign_engine.run_campaign(
            runs, out, scheduler=args.scheduler, workers=args.workers,
            keep_trajectories=args.keep_trajectories, progress=not args.quiet,
            retry_errors=args.retry_errors)
    except KeyboardInterrupt:  # the finished rows are this command's: a rerun resumes them
        claim.commit([*(out / name for name in claim.previous if (out / name).exists()),
                      *engine_files(out)])
        raise
    rows = outcome.table.to_pylist()
    text, written = campaign_report.write_report(out, rows)
    written.append(write_text(out / "spec.toml", Path(args.spec).read_text()))
    meta = {"name": spec.name, "spec": str(args.spec), "version": rmfc_codegen.__version__,
            "runs": outcome.total, "skipped": outcome.skipped, "ran": outcome.ran,
            "failed_now": outcome.failed, "seconds": round(outcome.seconds, 3),
            "engine": engine, "max_runs": args.max_runs,
            "shipped_cache_entries": outcome.shipped}
    written.append(write_text(out / "campaign.json", json.dumps(meta, indent=2) + "\n"))
    claim.commit(written + engine_files(out))
    print(text)
    print(f"{outcome.ran} runs now ({outcome.failed} failed), {outcome.skipped} skipped, "
          f"{outcome.seconds:.1f} s; written to {out.resolve()}")
    return 1 if any(r["status"] != "ok" for r in rows) else 0
