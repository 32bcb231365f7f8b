"""Running a campaign on Dask: one task per run, one Parquet row per finished run, resumable.

- Engine: `dask.distributed`. By default a `LocalCluster` of one single-threaded worker
  process per core (BLAS, OpenMP and numba pools of one thread: `WORKER_ENV`), started and
  stopped here; with `scheduler` the same tasks go to an existing cluster (its workers need
  this package installed). Each task is `execute(run)`: the one runner (`runner.run`) on the
  run's Experiment, its summary flattened into a row.
- Compiled model: the runner finds the generated C in the content-addressed compile cache
  (`$RMFC_CACHE_DIR/build`, shared by the workers of one machine) and imports it once per
  process (`compile._LOADED`). For an existing cluster, whose workers may not share this
  disk, the client first sends the derived models and compiled libraries the runs need
  (`campaign_ship`: a worker plugin, installed under the same hash where missing, checked
  by its sha256); a worker whose key differs (another CPU) builds its own. `_PREPARED` is the
  worker-level memo of which models this worker has run: a row says whether its run was the
  first of its model on its worker (`cold`).
- Rows: `DIR/rows/<key>.parquet`, one small file per finished run, written to a temporary
  name and renamed as soon as the run finishes (readable at any moment with
  `pyarrow.dataset`: `read_rows`); `DIR/results.parquet` is every row of the campaign in the
  spec's order, combined at the end (also after Ctrl-C), reusing the previous combined file
  for the rows that did not change (`combine`).
- Nothing lost: a run whose key already has a row is skipped; a run that raises or ends
  non-finite gets a row with status "error"/"nonfinite" and its message, and the campaign
  goes on; a task whose worker dies is rescheduled by Dask on another worker (the nanny
  replaces the dead one), up to Dask's `allowed-failures`, after which it too is an "error"
  row; on Ctrl-C every finished row is already on disk.
"""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import socket
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute  # noqa: F401 - pa.compute
import pyarrow.dataset as pads
import pyarrow.parquet as pq
from distributed import Client, LocalCluster, WorkerPlugin, as_completed
from tqdm import tqdm

from rmfc_codegen.errors import CampaignError
from rmfc_codegen.experiments import campaign_ship, runner, writer
from rmfc_codegen.experiments.campaign import Run, columns, flatten_summary, model_key

ROWS, RESULTS, TRAJECTORIES = "rows", "results.parquet", "trajectories"
_ARROW = {"str": pa.string(), "float": pa.float64(), "int": pa.int64(), "bool": pa.bool_()}
_PREPARED: dict[str, float] = {}  # per worker process: model key -> seconds of its first run
TRAJECTORY_KEYS = writer.TRAJECTORY_ARRAYS
# Each local worker is one single-threaded process: BLAS, OpenMP and numba pools of one
# thread, so two workers on two cores never oversubscribe them (Dask's nanny sets the first
# three too; set here so the campaign does not depend on that default).
WORKER_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
              "NUMBA_NUM_THREADS": "1"}


def schema(runs: list[Run]) -> pa.Schema:
    """The Arrow schema of every row of `runs` (`campaign.columns`)."""
    return pa.schema([(name, _ARROW[kind]) for name, kind in columns(runs).items()])


def _finite(row: dict) -> bool:
    """Every number of the row's metrics finite, and the summary's own `finite` flag."""
    if row.get("finite") is False:
        return False
    return all(bool(np.isfinite(v)) for v in row.values() if isinstance(v, float))


def execute(run: Run, keep: bool = False) -> dict:
    """One run on a worker: the runner on its experiment, the row it gives (never raises)."""
    start, cpu = time.perf_counter(), time.thread_time()
    mkey = model_key(run.experiment)
    row: dict = {"index": run.index, "key": run.key, **run.params,
                 "worker": f"{socket.gethostname()}:{os.getpid()}", "cold": mkey not in _PREPARED}
    try:
        result = runner.run(run.experiment)
    except Exception as exc:  # noqa: BLE001 - recorded with its message; the campaign goes on
        row.update(status="error", error=f"{type(exc).__name__}: {exc}")
    else:
        _PREPARED.setdefault(mkey, time.perf_counter() - start)
        traj = result.trajectory
        row.update(flatten_summary(result.summary, traj.tau, getattr(traj, "effort", None)),
                   run_seconds=result.seconds, cpu_seconds=time.thread_time() - cpu)
        ok = _finite(row)
        row.update(status="ok" if ok else "nonfinite",
                   error=None if ok else "non-finite values in the run's trajectory or metrics")
        if keep:
            row["_trajectory"] = {k: np.asarray(getattr(traj, k)) for k in TRAJECTORY_KEYS
                                  if hasattr(traj, k)}
    row["wall_seconds"] = time.perf_counter() - start
    row["finished_at"] = time.time()
    return row


def error_row(run: Run, message: str) -> dict:
    """The row of a run whose task itself failed (its worker died too often)."""
    return {"index": run.index, "key": run.key, **run.params, "status": "error",
            "error": message, "finished_at": time.time()}


def write_row(out: Path, row: dict, sch: pa.Schema) -> Path:
    """DIR/rows/<key>.parquet of one row (atomic)."""
    table = pa.Table.from_pylist([{k: row.get(k) for k in sch.names}], schema=sch)
    path = out / ROWS / f"{row['key']}.parquet"
    with writer.atomic_path(path) as tmp:
        pq.write_table(table, tmp)
    return path


def write_trajectory(out: Path, key: str, arrays: dict) -> str:
    """DIR/trajectories/<key>.npz (atomic); returns its path relative to DIR."""
    path = out / TRAJECTORIES / f"{key}.npz"
    path.parent.mkdir(parents=True, exist_ok=True)
    writer.write_npz(path, arrays)
    return path.relative_to(out).as_posix()


def read_rows(out: str | Path, sch: pa.Schema | None = None) -> pa.Table:
    """Every row on disk under DIR/rows (also while a campaign runs)."""
    rows = Path(out) / ROWS
    if not rows.is_dir() or not any(rows.glob("*.parquet")):
        return (sch or pa.schema([])).empty_table()
    return pads.dataset(rows, format="parquet", schema=sch).to_table()


def finished_keys(out: Path, retry_errors: bool = False) -> set[str]:
    """Keys with a row on disk (only status "ok" ones with `retry_errors`)."""
    keys = {p.stem for p in (out / ROWS).glob("*.parquet")}
    if retry_errors and keys:
        table = pads.dataset(out / ROWS, format="parquet").to_table(columns=["key", "status"])
        keys = {k for k, s in zip(table["key"].to_pylist(), table["status"].to_pylist(),
                                  strict=True) if s == "ok"}
    return keys


def combine(out: Path, runs: list[Run], sch: pa.Schema) -> pa.Table:
    """DIR/results.parquet: the rows of `runs` on disk, in the spec's order (atomic). The
    previous results.parquet (same schema) is reused for every row whose file is older than
    it, so resuming a finished campaign reads one file, not one per run; DIR/rows stays the
    record (a row rewritten since, by --retry-errors, is read again)."""
    order = {r.key: r.index for r in runs}
    files = {p.stem: p for p in (out / ROWS).glob("*.parquet") if p.stem in order}
    previous, stamp = None, 0
    if (out / RESULTS).is_file():
        with contextlib.suppress(OSError, pa.ArrowException):
            stamp = (out / RESULTS).stat().st_mtime_ns
            table = pq.read_table(out / RESULTS)
            previous = table if table.schema.equals(sch) else None
    kept = set(previous["key"].to_pylist()) & set(files) if previous is not None else set()
    fresh = [p for k, p in files.items() if k not in kept or p.stat().st_mtime_ns >= stamp]
    parts = [pads.dataset(fresh, format="parquet", schema=sch).to_table()] if fresh else []
    if previous is not None:
        keep = kept - {p.stem for p in fresh}
        parts.append(previous.filter(pa.compute.is_in(previous["key"],
                                                      value_set=pa.array(sorted(keep),
                                                                         pa.string()))))
    table = pa.concat_tables(parts) if parts else sch.empty_table()
    index = pa.array([order[k] for k in table["key"].to_pylist()], pa.int64())
    table = table.set_column(sch.get_field_index("index"), "index", index).sort_by("index")
    with writer.atomic_path(out / RESULTS) as tmp:
        pq.write_table(table, tmp)
    return table


class IgnoreInterrupt(WorkerPlugin):
    """Workers of the local cluster ignore SIGINT: Ctrl-C reaches the whole process group,
    and the command, not each worker, stops the campaign (closing the cluster)."""

    name = "rmfc-ignore-sigint"

    def setup(self, worker: object) -> None:
        with contextlib.suppress(ValueError):  # not the worker's main thread: leave it
            signal.signal(signal.SIGINT, signal.SIG_IGN)


def default_workers() -> int:
    """Worker processes of the local cluster: one per core this process may use."""
    return max(1, len(os.sched_getaffinity(0)))


@contextlib.contextmanager
def cluster_client(scheduler: str | None = None, workers: int | None = None) -> Iterator[Client]:
    """A Client of the cluster at `scheduler`, or of a LocalCluster of `workers` processes
    (default: one per core), closed on exit."""
    if scheduler is not None:
        try:
            client = Client(scheduler, timeout=30)
        except (OSError, TimeoutError) as exc:
            raise CampaignError(f"--scheduler {scheduler}: cannot connect ({exc})") from None
        try:
            yield client
        finally:
            client.close()
        return
    n = workers or default_workers()
    cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                           dashboard_address=":0", silence_logs=logging.ERROR,
                           env=dict(WORKER_ENV))
    try:
        with Client(cluster) as client:
            client.register_plugin(IgnoreInterrupt())  # also on workers that replace others
            yield client
    finally:
        cluster.close()


@dataclass(frozen=True)
class Outcome:
    """What a campaign did: runs in it, skipped (already on disk), run now, failed now,
    wall seconds, the combined table (DIR/results.parquet), cache entries shipped."""

    total: int
    skipped: int
    ran: int
    failed: int
    seconds: float
    table: pa.Table
    shipped: int = 0  # cache entries sent to the workers (`campaign_ship`)


def _collect(client: Client, todo: list[Run], out: Path, sch: pa.Schema, keep: bool,
             progress: bool, on_row: Callable[[dict], None] | None) -> tuple[int, int]:
    """Submit every run, write each row as its task finishes; (rows written, failed)."""
    by_key = {f"rmfc-run-{r.key}": r for r in todo}
    futures = [client.submit(execute, r, keep, key=k, pure=False, retries=2)
               for k, r in by_key.items()]
    written = failed = 0
    bar = tqdm(total=len(todo), disable=not progress, file=sys.stderr, unit="run",
               dynamic_ncols=True)
    try:
        # results come with their futures, gathered in batches by as_completed's own thread
        for fut, result in as_completed(futures, with_results=True, raise_errors=False):
            run = by_key[fut.key]
            if isinstance(result, dict):
                row = result
            else:  # the task itself failed: its worker died more often than allowed
                row = error_row(run, f"{type(result).__name__}: {result}")
            arrays = row.pop("_trajectory", None)
            if arrays is not None:
                row["trajectory"] = write_trajectory(out, run.key, arrays)
            write_row(out, row, sch)
            fut.release()
            written += 1
            failed += row["status"] != "ok"
            bar.set_postfix(done=written - failed, failed=failed, refresh=False)
            bar.update(1)
            if on_row is not None:
                on_row(row)
    finally:
        bar.close()
        client.cancel([f for f in futures if not f.done()])
    return written, failed


def run_campaign(runs: list[Run], out: str | Path, *, scheduler: str | None = None,
                 workers: int | None = None, keep_trajectories: bool = False,
                 progress: bool = True, retry_errors: bool = False,
                 client: Client | None = None,
                 on_row: Callable[[dict], None] | None = None,
                 ship_models: bool | None = None) -> Outcome:
    """Run every run of `runs` that has no row in `out` yet (module docstring); `client`
    uses that Dask client instead of starting a cluster; `on_row` sees each row written;
    `ship_models` sends the compiled models to the workers (`campaign_ship`; default: for
    an existing cluster, `scheduler` or `client`, whose workers may not share this disk)."""
    start = time.perf_counter()
    out = Path(out)
    (out / ROWS).mkdir(parents=True, exist_ok=True)
    sch = schema(runs)
    done = finished_keys(out, retry_errors)
    todo = [r for r in runs if r.key not in done]
    ran = failed = shipped = 0
    try:
        if todo:
            with (contextlib.nullcontext(client) if client is not None
                  else cluster_client(scheduler, workers)) as c:
                if ship_models or (ship_models is None and (client is not None or scheduler)):
                    shipped = len(campaign_ship.ship(c, todo))
                ran, failed = _collect(c, todo, out, sch, keep_trajectories, progress, on_row)
    finally:  # also on Ctrl-C: results.parquet holds every finished row
        table = combine(out, runs, sch)
    return Outcome(len(runs), len(runs) - len(todo), ran, failed,
                   time.perf_counter() - start, table, shipped)
