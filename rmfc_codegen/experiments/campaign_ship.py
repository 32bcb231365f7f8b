"""Shipping a campaign's compiled models to workers that do not share the client's disk.

A run needs two kinds of content-addressed cache entries, both keyed by a hash of what
determines their bytes:
- derived dynamics, `$RMFC_CACHE_DIR/derive/<key>.json` (`derive.cache`), of its design
  model and its plant;
- the compiled closed loop of a continuous run on a compiled backend (driver, integrator),
  `$RMFC_CACHE_DIR/build/<key>/` (`compile.build_library`): the library and its meta.json,
  whose sha256 of the library is checked before every load.
The client finds (or builds) them once per model (`entries_for`, one run of each
`campaign.model_key`) and sends their bytes in a Dask worker plugin (`CacheShipment`); each
worker, also one that joins later (a replacement), installs every entry that its own cache
lacks, under the same name, after checking the bytes' sha256 and, for a library, that its
meta.json names this key and this checksum; a temporary name and a rename keep a reader
from ever seeing half an entry. A worker whose cache key differs (another CPU under
-march=native, another Python) never looks under the shipped name and builds its own, keyed
by its hash: a shipped library is only ever loaded where it was built for.

Not shipped: the sampled loop's exported-C controller (`controller = "exported"`), whose
library embeds each run's theta0, so each run has its own library key: it is built where
the run runs. The CasADi sampled loop has no compiled library (CasADi's virtual machine and
CVODES), only the derived dynamics.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import os
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

from distributed import WorkerPlugin

import derive
from derive import cache as derive_cache
from rmfc_codegen import backends, build
from rmfc_codegen import compile as rc_compile
from rmfc_codegen.experiments import runner
from rmfc_codegen.experiments.campaign import Run, model_key
from rmfc_codegen.experiments.experiment import Continuous

COMPILED_BACKENDS = ("driver", "integrator")  # backends whose closed loop is a C library
INSTALLED: list[str] = []  # per worker process: "<kind>/<name>" of each entry it installed


@dataclass(frozen=True)
class CacheEntry:
    """One cache entry as bytes: kind "derive" (a file `name`) or "build" (a directory
    `name` holding `files`), and the sha256 of each file's bytes."""

    kind: str
    name: str
    files: dict[str, bytes]

    def digests(self) -> dict[str, str]:
        return {k: hashlib.sha256(v).hexdigest() for k, v in self.files.items()}


def _derive_entry(arm: object) -> CacheEntry | None:
    path = derive.derive_dynamics(arm).stats.cache_path
    if path is None:  # the cache directory is not writable: nothing to ship
        return None
    path = Path(path)
    return CacheEntry("derive", path.name, {path.name: path.read_bytes()})


def _build_entry(directory: Path) -> CacheEntry:
    meta = json.loads((directory / rc_compile.META).read_text())
    files = {name: (directory / name).read_bytes() for name in (rc_compile.META, meta["library"])}
    return CacheEntry("build", directory.name, files)


def entries_for(runs: list[Run]) -> list[CacheEntry]:
    """The cache entries the runs need (module docstring), built here if missing; one run
    of each model key looked at, each entry once."""
    seen: dict[tuple[str, str], CacheEntry] = {}
    models: set[str] = set()
    for run in runs:
        e = run.experiment
        mkey = model_key(e)
        if mkey in models:
            continue
        models.add(mkey)
        for arm in (e.model, e.plant):
            entry = _derive_entry(arm)
            if entry is not None:
                seen.setdefault((entry.kind, entry.name), entry)
        if isinstance(e.loop, Continuous) and (e.loop.backend or runner.default_backend()
                                               ) in COMPILED_BACKENDS:
            plant = derive.derive_dynamics(e.plant)
            cm = backends.compiled_closed_loop(build.build_closed_loop(e.config, plant))
            entry = _build_entry(Path(cm.directory))
            seen.setdefault((entry.kind, entry.name), entry)
    return list(seen.values())


def _check(entry: CacheEntry, digests: dict[str, str]) -> None:
    """The bytes arrived whole, and a library's meta.json names this key and checksum."""
    if entry.digests() != digests:
        raise ValueError(f"{entry.kind}/{entry.name}: bytes differ from their sha256")
    if entry.kind == "build":
        meta = json.loads(entry.files[rc_compile.META])
        if meta.get("key") != entry.name or digests.get(meta.get("library")) != meta.get(
                "sha256"):
            raise ValueError(f"build/{entry.name}: meta.json does not match its library")


def install(entry: CacheEntry, digests: dict[str, str]) -> bool:
    """Put `entry` into this process's cache if it lacks it; True if installed now."""
    _check(entry, digests)
    if entry.kind == "derive":
        directory = derive_cache.default_cache_dir()
        key = entry.name.removesuffix(".json")
        if derive_cache.read(directory, key) is not None:
            return False
        directory.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{key[:16]}.", suffix=".tmp", dir=directory)
        with os.fdopen(fd, "wb") as fh:
            fh.write(entry.files[entry.name])
        os.replace(tmp, directory / entry.name)
        if derive_cache.read(directory, key) is None:  # not a valid entry: never used
            (directory / entry.name).unlink(missing_ok=True)
            raise ValueError(f"derive/{entry.name}: not a valid cache entry")
        return True
    root = rc_compile.cache_root()
    target = root / entry.name
    meta_path = target / rc_compile.META
    if meta_path.is_file():
        with contextlib.suppress(OSError, ValueError, KeyError):
            meta = json.loads(meta_path.read_text())
            lib = target / meta["library"]
            if lib.is_file() and hashlib.sha256(lib.read_bytes()).hexdigest() == meta["sha256"]:
                return False
    root.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".ship-{entry.name[:16]}-", dir=root))
    try:
        for name, data in entry.files.items():
            (tmp / name).write_bytes(data)
        tmp.chmod(0o755)
        if target.exists():  # damaged (failed the check above): replaced, never loaded
            shutil.rmtree(target, ignore_errors=True)
        try:
            os.rename(tmp, target)
        except OSError:  # another process installed or built it at the same moment
            return False
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return True


class CacheShipment(WorkerPlugin):
    """A worker plugin carrying cache entries (module docstring); registered once per
    campaign, it also runs on every worker that joins later."""

    def __init__(self, entries: list[CacheEntry]) -> None:
        self.entries = entries
        self.digests = [e.digests() for e in entries]
        names = sorted(f"{e.kind}/{e.name}" for e in entries)
        self.name = "rmfc-cache-" + hashlib.sha256("\n".join(names).encode()).hexdigest()[:16]

    def setup(self, worker: object) -> None:
        for entry, digests in zip(self.entries, self.digests, strict=True):
            try:
                if install(entry, digests):
                    INSTALLED.append(f"{entry.kind}/{entry.name}")
            except (OSError, ValueError) as exc:  # the worker builds it itself, as without
                logging.getLogger(__name__).warning("not installed: %s", exc)


def installed() -> list[str]:
    """What this worker process installed from shipments (for tests: `client.run`)."""
    return list(INSTALLED)


def ship(client: object, runs: list[Run]) -> list[CacheEntry]:
    """Send the runs' cache entries to every worker of `client`'s cluster (and to the ones
    that join later); returns the entries sent."""
    entries = entries_for(runs)
    if entries:
        client.register_plugin(CacheShipment(entries))
    return entries
