"""cffi build of a generated model, with an on-disk cache that survives crashes and races.

`compile_library(source, cdef, name=...)` compiles any C source with its cffi declarations
and returns a loaded `Library` (ffi, lib, path); `load(model)` does so for a
`generate.GeneratedModel` and returns a `CompiledModel` with NumPy-level calls. The build
is an API-mode cffi extension module (`set_source` + `compile`) whose C is
`#include "<name>.c"`, the source saved under that name, so gcc's messages name that file
and its lines. Flags: `DEFAULT_FLAGS` (-O2) unless given; `FAST_FLAGS` for simulation.

Cache: `$RMFC_CACHE_DIR/build`, else `~/.cache/rmfc-codegen/build`; one directory per key, the
SHA-256 of the generated source, the cffi declarations, the compiler flags, the package and
generator versions and the Python ABI. Safety:
- a build happens in a private temporary directory, is checked (an ELF file, its SHA-256
  recorded in `meta.json`), and only then renamed into place, an atomic step: a reader
  never sees a half-written entry;
- before loading, the library's SHA-256 is checked against `meta.json`: a truncated or
  altered file is deleted and rebuilt, never loaded;
- builders of the same key take an exclusive `fcntl` lock, so concurrent processes build
  once; if the lock is unavailable, the unique temporary name plus rename still keeps
  entries whole (the loser of the rename discards its copy);
- a compiler failure raises `CompileError` with gcc's messages and the path of the kept
  source file (`<cache>/failed/<key>/`).
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import importlib.machinery
import importlib.util
import json
import os
import platform
import secrets
import shutil
import sys
import tempfile
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cffi
import numpy as np

from rmfc_codegen import __version__
from rmfc_codegen.generate import GENERATOR_VERSION, GeneratedModel

# The documented default: plain -O2 (cffi alone would give Python's -g -O3).
DEFAULT_FLAGS: tuple[str, ...] = ("-O2",)
# What the compiled simulation backends use (env RMFC_CFLAGS overrides): -O2 plus options that
# let gcc vectorise CasADi's element-wise loops without changing a single result:
# -fno-math-errno (sqrt inline; CasADi never reads errno), -fvect-cost-model=dynamic (loops
# with run-time alias checks), -march=native (AVX), -ffp-contract=off (no fused multiply-add,
# so the arithmetic stays the virtual machine's, bit for bit). ~5x faster at n = 2.
# -fpeel-loops: gcc then unrolls the driver's short loops over its SUM_LANES partial sums,
# which keeps the sums in registers (at plain -O2 they go through memory on every entry;
# `RMFC_CFLAGS="<these flags without it>" python benchmarks/closed_loop.py --no-full`: driver
# / Numba 0.65 dead zone, 0.56 adapting, against 0.41 / 0.44); no effect on a result.
FAST_FLAGS: tuple[str, ...] = (
    "-O2", "-fno-math-errno", "-fvect-cost-model=dynamic", "-march=native", "-ffp-contract=off",
    "-fpeel-loops",
)
CACHE_ENV = "RMFC_CACHE_DIR"
FLAGS_ENV = "RMFC_CFLAGS"
META = "meta.json"


def simulation_flags() -> tuple[str, ...]:
    """Flags of the compiled simulation backends: $RMFC_CFLAGS (split on spaces) or FAST_FLAGS."""
    env = os.environ.get(FLAGS_ENV)
    return tuple(env.split()) if env is not None else FAST_FLAGS


class CompileError(RuntimeError):
    """The C compiler rejected a generated file: `stderr` holds its messages, `path` the file."""

    def __init__(self, path: Path, stderr: str) -> None:
        self.path = Path(path)
        self.stderr = stderr
        super().__init__(f"C compilation of {self.path} failed:\n{stderr.strip()}")


def cache_root() -> Path:
    """The build cache: $RMFC_CACHE_DIR/build, else ~/.cache/rmfc-codegen/build (the derive
    stage's cache sits beside it, in .../derive)."""
    env = os.environ.get(CACHE_ENV)
    return (Path(env) if env else Path.home() / ".cache" / "rmfc-codegen") / "build"


def effective_flags(flags: Sequence[str]) -> list[str]:
    """Arguments appended to gcc's command line. Python's own CFLAGS (which cffi uses) hold
    `-g -O3`; later options win, so `-g0` first cancels the debug info and the caller's flags
    (default -O2) set the optimisation level."""
    return ["-g0", *flags]


def cache_key(source: str, cdef: str, flags: Sequence[str]) -> str:
    """SHA-256 of everything that determines the built library's bytes."""
    blob = json.dumps(
        {
            "source": source,
            "cdef": cdef,
            "flags": effective_flags(flags),
            "package": __version__,
            "generator": GENERATOR_VERSION,
            "cffi": cffi.__version__,
            "abi": sys.implementation.cache_tag,
            "platform": sys.platform,
            "cpu": _cpu_identity() if any("native" in f for f in flags) else "",
        },
        sort_keys=True,
    )
    return hashlib.sha256(blob.encode()).hexdigest()


def _cpu_identity() -> str:
    """The CPU's model and feature flags: with -march=native the library is only valid on a
    CPU like this one, so they are part of the cache key."""
    info = platform.machine() + platform.processor()
    try:
        with open("/proc/cpuinfo") as fh:
            lines = [ln for ln in fh if ln.startswith(("model name", "flags", "Features"))]
        info += "".join(sorted(set(lines)))
    except OSError:
        pass
    return hashlib.sha256(info.encode()).hexdigest()


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _read_meta(entry: Path) -> dict | None:
    """The entry's metadata if the entry is whole (library present, checksum matches)."""
    try:
        meta = json.loads((entry / META).read_text())
        lib = entry / meta["library"]
        if lib.stat().st_size > 0 and _sha256(lib) == meta["sha256"]:
            return meta
    except (OSError, ValueError, KeyError, TypeError):
        pass
    return None


@contextlib.contextmanager
def _lock(path: Path) -> Iterator[bool]:
    """Exclusive advisory lock on `path` (created if needed); yields whether it is held (False
    where flock fails, e.g. a file system without locks: the rename still keeps entries whole)."""
    fh = open(path, "a+")  # noqa: SIM115 - held for the duration of the block
    try:
        try:
            fcntl.flock(fh, fcntl.LOCK_EX)
            locked = True
        except OSError:
            locked = False
        yield locked
    finally:
        fh.close()  # releases the lock


@contextlib.contextmanager
def _captured_output(log: Path) -> Iterator[None]:
    """Send file descriptors 1 and 2 (gcc's messages, run as a child process) to `log`."""
    sys.stdout.flush()
    sys.stderr.flush()
    saved = [os.dup(1), os.dup(2)]
    with open(log, "wb") as fh:
        os.dup2(fh.fileno(), 1)
        os.dup2(fh.fileno(), 2)
        try:
            yield
        finally:
            os.dup2(saved[0], 1)
            os.dup2(saved[1], 2)
            for fd in saved:
                os.close(fd)


def _compile_into(
    tmp: Path, source: str, cdef: str, name: str, flags: Sequence[str], key: str
) -> dict:
    """Compile `source` (saved as `<name>.c`) in directory `tmp`; return the metadata of the
    finished entry. On failure, keep the source under `<cache>/failed/<key>/`."""
    src = tmp / f"{name}.c"
    src.write_text(source)
    # A fresh module name per build: CPython caches extension modules by name and file, so
    # a rebuilt library must not reuse the name of one already loaded in this process.
    module = f"_{name}_{key[:16]}_{secrets.token_hex(4)}"
    ffi = cffi.FFI()
    ffi.cdef(cdef)
    ffi.set_source(
        module,
        f'#include "{src.name}"\n',
        include_dirs=[str(tmp)],
        extra_compile_args=effective_flags(flags),
    )
    log = tmp / "compile.log"
    try:
        with _captured_output(log):
            built = Path(ffi.compile(tmpdir=str(tmp), verbose=False))
    except Exception as exc:  # cffi wraps distutils' errors in several types
        messages = log.read_text(errors="replace") if log.exists() else ""
        failed = tmp.parent / "failed" / key
        shutil.rmtree(failed, ignore_errors=True)
        failed.mkdir(parents=True)
        kept = failed / src.name
        shutil.copyfile(src, kept)
        text = messages.replace(str(src), str(kept)).strip() or f"{type(exc).__name__}: {exc}"
        raise CompileError(kept, text) from None
    if built.read_bytes()[:4] != b"\x7fELF":
        raise CompileError(src, f"compiler output {built} is not an ELF shared library")
    # keep the library, the source and the log; drop objects and cffi's wrapper
    for item in tmp.iterdir():
        if item not in (built, src, log):
            shutil.rmtree(item) if item.is_dir() else item.unlink()
    meta = {
        "module": module,
        "library": built.name,
        "sha256": _sha256(built),
        "source": src.name,
        "flags": effective_flags(flags),
        "key": key,
    }
    (tmp / META).write_text(json.dumps(meta, indent=1, sort_keys=True))
    tmp.chmod(0o755)  # mkdtemp makes it private; the entry is a plain shared cache directory
    return meta


def build_library(
    source: str,
    cdef: str,
    *,
    name: str = "rmfc",
    flags: Sequence[str] = DEFAULT_FLAGS,
    cache: Path | None = None,
) -> Path:
    """The cache entry of C `source` with cffi declarations `cdef` (built if missing or
    damaged); returns its directory."""
    if not name.isidentifier():
        raise ValueError(f"name {name!r} must be a C identifier")
    root = Path(cache) if cache is not None else cache_root()
    root.mkdir(parents=True, exist_ok=True)
    key = cache_key(source, cdef, flags)
    entry = root / key
    if _read_meta(entry) is not None:
        return entry
    with _lock(root / f"{key}.lock") as locked:
        if _read_meta(entry) is not None:  # built by another process while we waited
            return entry
        if entry.exists():  # damaged: never loaded, rebuilt
            shutil.rmtree(entry)
        if locked:  # no one else builds this key now: earlier temporaries are from crashes
            for stale in root.glob(f".tmp-{key[:16]}-*"):
                shutil.rmtree(stale, ignore_errors=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".tmp-{key[:16]}-", dir=root))
        try:
            _compile_into(tmp, source, cdef, name, flags, key)
            try:
                os.rename(tmp, entry)
            except OSError:  # another builder got there first without the lock
                if _read_meta(entry) is None:
                    raise
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
    return entry


_LOADED: dict[tuple[str, str], object] = {}


def _import(path: Path, module: str, sha: str) -> object:
    """Import the extension module at `path` once per process."""
    key = (str(path), sha)
    if key not in _LOADED:
        loader = importlib.machinery.ExtensionFileLoader(module, str(path))
        spec = importlib.util.spec_from_file_location(module, str(path), loader=loader)
        mod = importlib.util.module_from_spec(spec)
        loader.exec_module(mod)
        _LOADED[key] = mod
    return _LOADED[key]


@dataclass(frozen=True)
class Library:
    """A loaded cffi build: `ffi`, `lib` (the declared entry points), `path` of the shared
    library (also loadable by `casadi.external`) and `directory`, its cache entry."""

    ffi: cffi.FFI
    lib: object
    path: Path
    directory: Path


def compile_library(
    source: str,
    cdef: str,
    *,
    name: str = "rmfc",
    flags: Sequence[str] = DEFAULT_FLAGS,
    cache: Path | None = None,
) -> Library:
    """Compile C `source` into a cffi extension module exposing `cdef` (cached, see the module
    docstring) and load it. Raises CompileError with gcc's messages and the file's path."""
    for _ in range(2):
        entry = build_library(source, cdef, name=name, flags=flags, cache=cache)
        meta = _read_meta(entry)
        if meta is not None:
            break
    else:
        raise RuntimeError(f"cache entry {entry} fails its checksum right after a rebuild")
    path = entry / meta["library"]
    mod = _import(path, meta["module"], meta["sha256"])
    return Library(ffi=mod.ffi, lib=mod.lib, path=path, directory=entry)


@dataclass(eq=False)
class CompiledModel:
    """A loaded generated model: `lib` holds the generated entry points, `library` is the
    .so path (also loadable with `casadi.external`), `directory` the cache entry."""

    model: GeneratedModel
    ffi: cffi.FFI
    lib: object
    library: Path
    directory: Path
    int_dtype: np.dtype = field(init=False)

    def __post_init__(self) -> None:
        size = self.ffi.sizeof(self.model.casadi_int)
        self.int_dtype = np.dtype(f"i{size}")

    def ptr(self, a: np.ndarray, ctype: str = "double *"):
        """A C pointer into contiguous array `a` (which must outlive its use)."""
        return self.ffi.cast(ctype, self.ffi.from_buffer(a))

    def call(self, key: str, *inputs: np.ndarray | float) -> tuple[np.ndarray, ...]:
        """Evaluate `<prefix>_<key>` on dense inputs; returns its outputs as float arrays.
        Each call allocates its work arrays: for tests and occasional use, not hot loops."""
        spec = self.model.function(key)
        if len(inputs) != len(spec.nnz_in):
            raise ValueError(f"{spec.name} takes {len(spec.nnz_in)} inputs, got {len(inputs)}")
        ins = []
        for i, (a, nnz) in enumerate(zip(inputs, spec.nnz_in, strict=True)):
            arr = np.ascontiguousarray(np.asarray(a, dtype=float).ravel())
            if arr.size != nnz:
                raise ValueError(f"{spec.name} input {i}: needs {nnz} entries, got {arr.size}")
            ins.append(arr if arr.size else np.zeros(1))
        outs = [np.empty(max(nnz, 1)) for nnz in spec.nnz_out]
        arg = self.ffi.new(f"double *[{max(spec.sz_arg, 1)}]")
        res = self.ffi.new(f"double *[{max(spec.sz_res, 1)}]")
        for i, a in enumerate(ins):
            arg[i] = self.ptr(a)
        for i, a in enumerate(outs):
            res[i] = self.ptr(a)
        iw = np.zeros(max(spec.sz_iw, 1), dtype=self.int_dtype)
        w = np.zeros(max(spec.sz_w, 1))
        ci = self.model.casadi_int
        rc = getattr(self.lib, spec.name)(arg, res, self.ptr(iw, f"{ci} *"), self.ptr(w), 0)
        if rc:
            raise RuntimeError(f"{spec.name} returned {rc}")
        return tuple(o[:nnz] for o, nnz in zip(outs, spec.nnz_out, strict=True))


def load(
    model: GeneratedModel, flags: Sequence[str] = DEFAULT_FLAGS, cache: Path | None = None
) -> CompiledModel:
    """Build (or find in the cache) and load a generated model."""
    lib = compile_library(
        model.source, model.cdef, name=f"{model.prefix}_model", flags=flags, cache=cache
    )
    return CompiledModel(
        model=model, ffi=lib.ffi, lib=lib.lib, library=lib.path, directory=lib.directory
    )
