"""compile.py: cffi build, on-disk cache keyed by source and flags, checksum-verified loads,
readable compiler errors, concurrent builders; and QUICK_BUILD_FLAGS, the cheaper build other
test modules use where their time is gcc's (`quick_build`), computing FAST_FLAGS' numbers."""

from __future__ import annotations

import json
import multiprocessing as mp
import os
from pathlib import Path

import numpy as np
import pytest

from rmfc_codegen import compile as cc

LONG_RUN = bool(os.environ.get("RMFC_LONG_RUN"))
# RMFC_CFLAGS of tests whose time is the build, not the run, of generated C (a three-joint ETD2
# unit: 1 s at -O0, 9 s at FAST_FLAGS): no optimisation, and, as in FAST_FLAGS, no contracted
# multiply-add and no fast-math, so every operation rounds as in the FAST_FLAGS build
# (test_quick_build_flags_compute_the_fast_flags_numbers) but the split driver's rule-sum
# dots, which call fma() where -march=native gives FP_FAST_FMA (an ulp a term; the tests that
# use it compare figures to tolerances, not bits).
QUICK_BUILD_FLAGS = "-O0 -ffp-contract=off"


def quick_build(monkeypatch: pytest.MonkeyPatch) -> None:
    """Build this test's generated C with QUICK_BUILD_FLAGS (FAST_FLAGS with RMFC_LONG_RUN=1)."""
    if not LONG_RUN:
        monkeypatch.setenv(cc.FLAGS_ENV, QUICK_BUILD_FLAGS)


SOURCE = """
double twice(double x) { return 2.0 * x; }
"""
CDEF = "double twice(double x);"


@pytest.fixture
def cache(tmp_path, monkeypatch):
    root = tmp_path / "cache"
    monkeypatch.setenv("RMFC_CACHE_DIR", str(root))
    return root / "build"


def _entry_library(entry: Path) -> Path:
    meta = json.loads((entry / "meta.json").read_text())
    return entry / meta["library"]


def test_builds_loads_and_caches(cache):
    lib = cc.compile_library(SOURCE, CDEF, name="t_basic")
    assert lib.lib.twice(1.5) == 3.0
    assert lib.directory.parent == cache  # $RMFC_CACHE_DIR/build
    assert (lib.directory / "t_basic.c").read_text() == SOURCE
    mtime = lib.path.stat().st_mtime_ns
    again = cc.compile_library(SOURCE, CDEF, name="t_basic")
    assert again.path == lib.path and again.path.stat().st_mtime_ns == mtime  # no rebuild
    assert [p.name for p in cache.iterdir() if p.name.startswith(".tmp")] == []


def test_key_follows_source_and_flags(cache):
    a = cc.build_library(SOURCE, CDEF, name="t_key")
    b = cc.build_library(SOURCE + "\n/* changed */\n", CDEF, name="t_key")
    c = cc.build_library(SOURCE, CDEF, name="t_key", flags=("-O1",))
    assert len({a, b, c}) == 3
    assert cc.effective_flags(("-O2",))[-1] == "-O2"  # ours come last, after cffi's -g -O3
    meta = json.loads((c / "meta.json").read_text())
    assert meta["flags"] == ["-g0", "-O1"]


def test_rebuilds_after_source_change(cache):
    first = cc.compile_library(SOURCE, CDEF, name="t_change")
    changed = SOURCE.replace("2.0 * x", "3.0 * x")
    second = cc.compile_library(changed, CDEF, name="t_change")
    assert second.directory != first.directory
    assert second.lib.twice(1.0) == 3.0


def test_truncated_library_is_rebuilt_not_loaded(cache):
    entry = cc.build_library(SOURCE, CDEF, name="t_trunc")
    library = _entry_library(entry)
    size = library.stat().st_size
    with open(library, "r+b") as fh:  # a crash half-way through a copy, a full disk, ...
        fh.truncate(size // 2)
    lib = cc.compile_library(SOURCE, CDEF, name="t_trunc")
    assert lib.lib.twice(2.0) == 4.0
    assert lib.path.stat().st_size == size
    assert lib.path != library  # a fresh module name: never the damaged one


def test_corrupt_metadata_is_rebuilt(cache):
    entry = cc.build_library(SOURCE, CDEF, name="t_meta")
    (entry / "meta.json").write_text("{not json")
    lib = cc.compile_library(SOURCE, CDEF, name="t_meta")
    assert lib.lib.twice(0.5) == 1.0


def test_syntax_error_reports_compiler_message_and_file(cache):
    broken = SOURCE + "\nint broken(void) { return 1 }\n"  # missing ';'
    with pytest.raises(cc.CompileError) as info:
        cc.compile_library(broken, CDEF + "\nint broken(void);", name="t_broken")
    err = info.value
    assert err.path.name == "t_broken.c" and err.path.exists()
    assert "int broken(void) { return 1 }" in err.path.read_text()
    assert "error" in err.stderr and "t_broken.c:" in err.stderr  # gcc's file:line: error
    assert str(err.path) in str(err)
    assert not any(p.name.startswith(".tmp") for p in cache.iterdir())


def _build_in_child(source: str, cdef: str, root: str, queue) -> None:
    import os

    os.environ["RMFC_CACHE_DIR"] = root
    from rmfc_codegen import compile as child_cc

    try:
        lib = child_cc.compile_library(source, cdef, name="t_race")
        queue.put((str(lib.directory), lib.lib.twice(4.0)))
    except Exception as exc:  # report instead of leaving the parent waiting
        queue.put((f"{type(exc).__name__}: {exc}", None))


def test_concurrent_builds_both_succeed(cache, tmp_path):
    # a source of its own, so that neither child finds it in the cache
    source = SOURCE + "\n/* race */\n" + "".join(
        f"double filler{k}(double x) {{ return x + {k}; }}\n" for k in range(200)
    )
    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    procs = [ctx.Process(target=_build_in_child, args=(source, CDEF, str(tmp_path / "cache"),
                                                      queue)) for _ in range(2)]
    for p in procs:
        p.start()
    results = [queue.get(timeout=90) for _ in procs]
    for p in procs:
        p.join(timeout=60)
        assert p.exitcode == 0
    assert [r[1] for r in results] == [8.0, 8.0]
    assert results[0][0] == results[1][0]  # one entry, loaded by both
    entries = [p for p in cache.iterdir() if p.is_dir() and not p.name.startswith(".")]
    assert len(entries) == 1


def small_model():
    """A generated model of a 3-state toy closed loop (rhs, outputs, box, driver)."""
    import casadi as ca

    from rmfc_codegen.generate import GenerateOptions, Layout, generate_functions

    x = ca.MX.sym("x", 3)
    t = ca.MX.sym("t")
    nz = ca.MX.sym("noise", 2)
    p = ca.MX.sym("p", 1)
    rhs = ca.Function("m_rhs", [x, t, nz, p], [-x * p + t + ca.sum1(nz)])
    outputs = ca.Function("m_outputs", [x, t, nz, p], [ca.vertcat(x[0], x[1], x[2])])
    box = ca.Function("m_box", [x], [ca.fmax(0, x[2] - 1)])
    lay = Layout(n=1, n_x=3, n_p=1, n_y=3, q=(0, 1), qd=(1, 2), qM=(0, 1), qdM=(1, 2),
                 vartheta=(2, 3))
    return generate_functions({"rhs": rhs, "outputs": outputs, "box": box}, lay,
                              GenerateOptions(prefix="m"))


def test_generated_model_call_checks_sizes(cache):
    cm = cc.load(small_model())
    (xdot,) = cm.call("rhs", [1.0, 2.0, 3.0], 0.5, [0.1, 0.2], [2.0])
    assert xdot.tolist() == pytest.approx([-1.2, -3.2, -5.2])
    with pytest.raises(ValueError, match="needs 3 entries"):
        cm.call("rhs", [1.0, 2.0], 0.5, [0.1, 0.2], [2.0])


def test_syntax_error_in_generated_source_names_the_file(cache):
    from dataclasses import replace

    model = small_model()
    broken = model.source.replace("return 0;", "return 0", 1)  # drop one ';'
    line = broken[: broken.index("return 0\n")].count("\n") + 1
    with pytest.raises(cc.CompileError) as info:
        cc.load(replace(model, source=broken))
    err = info.value
    assert err.path.name == "m_model.c" and err.path.read_text() == broken
    assert f"m_model.c:{line + 1}:" in err.stderr or f"m_model.c:{line}:" in err.stderr
    assert "error" in err.stderr


# Element-wise loops (FAST_FLAGS vectorises them), a running sum and the libm calls CasADi's
# generated C makes.
KERNEL = r"""
#include <math.h>
void kernel(const double *x, double *y, int n)
{
    double s = 0.0;
    int i;
    for (i = 0; i < n; ++i) {
        double a = x[i] * x[i] - 0.5 * x[i] + 1e-3 * i;
        double b = exp(-a * a) / (1.0 + sqrt(fabs(a)));
        y[i] = tanh(3.0 * b - x[i]) + fmax(0.0, b - a * b) + sin(a) * cos(b) + fmin(a, b) / 7.0;
    }
    for (i = 0; i < n; ++i) s += y[i] * x[i];
    y[n] = s;
}
"""


def test_quick_build_flags_compute_the_fast_flags_numbers(cache):
    rng = np.random.default_rng(0)
    x = rng.uniform(-4, 4, 4096)
    out = {}
    for flags in (cc.FAST_FLAGS, tuple(QUICK_BUILD_FLAGS.split())):
        lib = cc.compile_library(KERNEL, "void kernel(const double *, double *, int);",
                                 name="t_flags", flags=flags)
        y = np.zeros(x.size + 1)
        lib.lib.kernel(lib.ffi.from_buffer("double[]", x),
                       lib.ffi.from_buffer("double[]", y), x.size)
        out[flags] = y.tobytes()
    assert len(set(out.values())) == 1
