"""The campaign engine's cost: runs per second with 1 and 2 workers (the scaling and its
efficiency), the overhead per run against calling the runner directly, the cost of shipping
the compiled model, and the resume time of a finished campaign.

    python benchmarks/campaign.py [--runs 16] [--horizon 12] [--repeat 2] [--large]

Runs: the paper arm, continuous RK4 at the default step, random theta0, seeds 0..runs-1,
`--horizon` s each (12 s: a little over 1 s of wall time per run on the development
machine, the issue's "runs of 1 s or more"; the result says whether the direct runs took
>= 1 s, `runs_of_1s_or_more`); per-joint rules, the campaign default. Every cache is warm:
  direct     `runner.run` on each run's Experiment in this process, one after the other,
             after one untimed run (it builds and loads the compiled model);
  1 worker   the same runs through `campaign_engine.run_campaign` on the command's own
             cluster (`campaign_engine.cluster_client`, single-threaded workers), each
             worker warmed by one untimed run pinned to it (cluster start-up timed apart);
  2 workers  the same on two workers.
Each of the three is timed --repeat times, interleaved, and the best kept (the machine is
shared). With `--runs` a multiple of 2 the two workers get equal shares, so the last run
does not leave a worker idle. Overhead per run = (1-worker wall time - direct wall time) /
runs, also relative to a direct run (target: under 5 %); `engine_per_run_s` is the part
outside the runner (wall time x workers / runs - the runner's own mean time inside the
workers); scaling = (2-worker runs/s) / (1-worker runs/s) (target: at least 1.8),
efficiency = scaling / 2. `runner_cpu_seconds_mean` (the worker thread's CPU time per run)
against `runner_seconds_mean` (its wall time) shows how much of a core the workers got, and
`load_average` what else ran. Shipping: the client's time to collect the runs' cache
entries (`campaign_ship.entries_for`) and their size (sent once per campaign, not timed in
the runs: a local cluster shares the disk and ships nothing). Resume: `run_campaign` again
into the finished folder (0 runs to do), and `rmfc campaign` as a command (Python start-up,
spec validation, keys, report). `--large` also times the resume of the 1600-run
examples/campaign_paper.toml with its horizon cut to 0.05 s (it runs it first: each of its
sampled runs costs about 0.6 s of set-up, so some 8 minutes on two quiet cores).
The last line is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

# Run as a script, this directory comes first on sys.path; keep it off (benchmarks/derive.py
# would shadow the derive package).
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).parent.resolve()]

from rmfc_codegen.experiments import campaign, campaign_ship, runner  # noqa: E402
from rmfc_codegen.experiments import campaign_engine as engine  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
TARGET_SCALING = 1.8  # the issue's: 2 workers against 1
TARGET_OVERHEAD_PCT = 5.0  # the issue's: per run, for runs of 1 s or more
WARM_HORIZON = 0.2  # s of the untimed run that warms each worker


def spec_text(runs: int, horizon: float) -> str:
    return (f'[campaign]\nname = "bench"\n[base]\narm = "paper_2link"\nhorizon = {horizon}\n'
            f'theta0 = "random"\n[axes]\nseed = {{ range = [0, {runs}] }}\n')


def warm_workers(client: object, run: campaign.Run) -> None:
    """One short run pinned to each worker: imports, closed loop, compiled library loaded."""
    short = replace(run, key="warm", experiment=replace(run.experiment, horizon=WARM_HORIZON))
    futures = [client.submit(engine.execute, short, key=f"warm-{addr}", pure=False,
                             workers=[addr], allow_other_workers=False)
               for addr in client.scheduler_info()["workers"]]
    assert all(f.result()["status"] == "ok" for f in futures)


def timed_campaign(runs: list, workers: int, out: Path) -> dict:
    """Cluster start-up, each worker warmed, then every run timed; seconds and runs/s."""
    t0 = time.perf_counter()
    with engine.cluster_client(workers=workers) as client:
        startup = time.perf_counter() - t0
        warm_workers(client, runs[0])
        threads = client.run(lambda: os.environ.get("OMP_NUM_THREADS"))
        load = os.getloadavg()[0]
        t1 = time.perf_counter()
        outcome = engine.run_campaign(runs, out, client=client, progress=False,
                                      ship_models=False)
        seconds = time.perf_counter() - t1
    assert outcome.ran == len(runs) and outcome.failed == 0, outcome
    inside = outcome.table["run_seconds"].to_pylist()
    cpu = outcome.table["cpu_seconds"].to_pylist()
    return {"workers": workers, "startup_s": round(startup, 2), "seconds": round(seconds, 3),
            "runs_per_s": round(len(runs) / seconds, 4),
            "runner_seconds_mean": round(sum(inside) / len(inside), 3),
            "runner_cpu_seconds_mean": round(sum(cpu) / len(cpu), 3),
            "cold_runs": sum(outcome.table["cold"].to_pylist()),
            "omp_threads": sorted(set(threads.values()), key=str),
            "load_average": load,
            "engine_per_run_s": round(seconds * workers / len(runs) - sum(inside) / len(inside),
                                      4)}


def resume_times(spec_path: Path, out: Path, runs: list) -> dict:
    """Engine resume (in process) and the whole command (a subprocess)."""
    t0 = time.perf_counter()
    again = engine.run_campaign(runs, out, progress=False)
    engine_s = time.perf_counter() - t0
    assert again.ran == 0 and again.skipped == len(runs)
    t1 = time.perf_counter()
    campaign.build_runs(campaign.load_spec(spec_path))
    build_s = time.perf_counter() - t1
    t2 = time.perf_counter()
    done = subprocess.run([sys.executable, "-m", "rmfc_codegen.cli", "campaign",
                           str(spec_path), "--out", str(out), "--quiet", "--force"],
                          capture_output=True, text=True)
    command_s = time.perf_counter() - t2
    assert done.returncode == 0 and f"0 runs now (0 failed), {len(runs)} skipped" in done.stdout, (
        done.stderr)
    return {"runs": len(runs), "engine_s": round(engine_s, 3),
            "spec_and_keys_s": round(build_s, 3), "command_s": round(command_s, 2)}


def shipping_cost(runs: list) -> dict:
    """What the client collects for workers without this disk (warm cache: no build)."""
    t0 = time.perf_counter()
    entries = campaign_ship.entries_for(runs)
    seconds = time.perf_counter() - t0
    return {"entries": len(entries), "collect_s": round(seconds, 3),
            "bytes": sum(len(b) for e in entries for b in e.files.values())}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=16)
    ap.add_argument("--horizon", type=float, default=12.0)
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--large", action="store_true")
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="rmfc-bench-campaign-"))
    spec_path = tmp / "bench.toml"
    spec_path.write_text(spec_text(args.runs, args.horizon))
    runs = campaign.build_runs(campaign.load_spec(spec_path))

    runner.run(runs[0].experiment)  # untimed: build and load the compiled model
    direct, direct_s = [], 0.0
    one = two = None
    finished = None
    for _ in range(args.repeat):  # interleaved, best of --repeat: the machine is shared
        t0 = time.perf_counter()
        direct = [runner.run(r.experiment).seconds for r in runs]
        direct_s = min(direct_s or 1e300, time.perf_counter() - t0)
        a = timed_campaign(runs, 1, Path(tempfile.mkdtemp(dir=tmp)))
        finished = Path(tempfile.mkdtemp(dir=tmp))
        b = timed_campaign(runs, 2, finished)
        one = a if one is None or a["seconds"] < one["seconds"] else one
        two = b if two is None or b["seconds"] < two["seconds"] else two
    shutil.copytree(finished, tmp / "finished")
    per_run = direct_s / len(runs)
    overhead = (one["seconds"] - direct_s) / len(runs)
    scaling = two["runs_per_s"] / one["runs_per_s"]
    result = {
        "runs": len(runs), "horizon_s": args.horizon,
        "direct_s": round(direct_s, 3), "direct_per_run_s": round(per_run, 3),
        "runs_of_1s_or_more": per_run >= 1.0,
        "direct_runs_per_s": round(len(runs) / direct_s, 4),
        "runner_seconds_mean": round(sum(direct) / len(direct), 3),
        "one_worker": one, "two_workers": two,
        "overhead_per_run_s": round(overhead, 4),
        "overhead_per_run_pct": round(100 * overhead / per_run, 2),
        "engine_per_run_pct_1_worker": round(100 * one["engine_per_run_s"] / per_run, 2),
        "scaling_2_vs_1": round(scaling, 3), "efficiency_2_workers": round(scaling / 2, 3),
        "shipping": shipping_cost(runs),
        "resume": resume_times(spec_path, tmp / "finished", runs),
    }
    result["targets_met"] = bool(scaling >= TARGET_SCALING
                                 and result["overhead_per_run_pct"] < TARGET_OVERHEAD_PCT
                                 and result["runs_of_1s_or_more"])
    if args.large:
        large = tmp / "paper.toml"
        large.write_text((ROOT / "examples" / "campaign_paper.toml").read_text().replace(
            "horizon = 20.0", "horizon = 0.05"))
        big = campaign.build_runs(campaign.load_spec(large))
        t1 = time.perf_counter()
        engine.run_campaign(big, tmp / "paper", progress=False)
        result["large_first_run_s"] = round(time.perf_counter() - t1, 1)
        result["large_resume"] = resume_times(large, tmp / "paper", big)
    if not result["runs_of_1s_or_more"]:
        print(f"note: a direct run took {per_run:.2f} s < 1 s; raise --horizon", file=sys.stderr)
    print(f"direct: {per_run:.3f} s per run; 1 worker {one['runs_per_s']:.3f} runs/s, "
          f"2 workers {two['runs_per_s']:.3f} runs/s (x{result['scaling_2_vs_1']}, efficiency "
          f"{result['efficiency_2_workers']:.0%}); overhead {overhead * 1e3:.1f} ms per run "
          f"({result['overhead_per_run_pct']} %); resume {result['resume']['engine_s']} s "
          f"(engine), {result['resume']['command_s']} s (command)")
    print(json.dumps(result))


if __name__ == "__main__":
    main()
