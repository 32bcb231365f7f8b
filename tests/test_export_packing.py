"""Tests of the work-array packer of the export (`rmfc_codegen.export.packing`).

`first_fit` is checked by brute force on random sets of slots with random live ranges (no two
slots live at one instruction share a real; never more room than the slots' sizes; for unit
slots with one range each, exactly the most slots live at once). `pack_work` is checked on
random CasADi graphs: the packed kernel, compiled with its work array allocated at exactly
the packed size (under AddressSanitizer where available), computes what CasADi's VM does.
"""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import casadi as ca
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rmfc_codegen.export import kernel, packing


@st.composite
def slot_sets(draw, unit: bool = False, single: bool = False):
    """(sizes, ranges): up to 12 slots, each 1..6 reals, with 1..3 closed ranges in [0, 30]."""
    count = draw(st.integers(1, 12))
    sizes, ranges = {}, {}
    for index in draw(st.lists(st.integers(0, 200), min_size=count, max_size=count, unique=True)):
        sizes[index] = 1 if unit else draw(st.integers(1, 6))
        spans = []
        for _ in range(1 if single else draw(st.integers(1, 3))):
            first = draw(st.integers(0, 30))
            spans.append((first, first + draw(st.integers(0, 10))))
        ranges[index] = sorted(spans)
    return sizes, ranges


def live(ranges) -> set[int]:
    """The instructions at which a slot holds a value (its closed ranges, enumerated)."""
    return {k for first, last in ranges for k in range(first, last + 1)}


@settings(max_examples=300, deadline=None)
@given(slot_sets(), st.integers(0, 50))
def test_first_fit_never_overlaps_slots_live_together(slots, base):
    sizes, ranges = slots
    offsets = packing.first_fit(sizes, ranges, base)
    assert set(offsets) == set(sizes)
    assert all(offsets[i] >= base for i in sizes)
    indices = sorted(sizes)
    for a in indices:
        for b in indices:
            if a < b and live(ranges[a]) & live(ranges[b]):
                cells_a = set(range(offsets[a], offsets[a] + sizes[a]))
                cells_b = set(range(offsets[b], offsets[b] + sizes[b]))
                assert not cells_a & cells_b, (a, b)
    need = max(offsets[i] + sizes[i] for i in sizes) - base
    assert need <= sum(sizes.values())
    busiest = max(sum(sizes[i] for i in sizes if k in live(ranges[i])) for k in range(41))
    assert need >= busiest


@settings(max_examples=300, deadline=None)
@given(slot_sets(unit=True, single=True))
def test_first_fit_of_unit_slots_uses_the_most_slots_live_at_once(slots):
    """Interval graphs coloured in order of their starts are coloured optimally."""
    sizes, ranges = slots
    offsets = packing.first_fit(sizes, ranges, 0)
    busiest = max(sum(1 for i in sizes if k in live(ranges[i])) for k in range(41))
    assert max(offsets[i] + 1 for i in sizes) == busiest


@settings(max_examples=300, deadline=None)
@given(slot_sets(), slot_sets())
def test_overlap_is_a_shared_instruction(one, other):
    for mine in one[1].values():
        for theirs in other[1].values():
            assert packing.overlap(mine, theirs) == bool(live(mine) & live(theirs))


def test_text_it_does_not_understand_is_left_alone():
    x = ca.MX.sym("x", 4)
    f = ca.Function("f", [x], [ca.sin(x)])
    text = "static int casadi_f0(const casadi_real** arg) { return 0; }"
    assert packing.pack_work(f, text) == (text, int(f.sz_w()))


def random_graph(seed: int) -> ca.Function:
    """A random MX graph over slices of one input (read in place by the generated C, the
    case CasADi's VM layout wastes room on), with vector and scalar intermediates."""
    rng = np.random.default_rng(seed)
    x = ca.MX.sym("x", 24)
    pool = [x[0:8], x[8:16], x[16:24], x[4:12]]
    unary = [ca.sin, ca.cos, ca.tanh, ca.atan, lambda v: ca.sqrt(ca.fabs(v))]
    for _ in range(int(rng.integers(6, 16))):
        a, b = (pool[int(j)] for j in rng.integers(0, len(pool), 2))
        op = int(rng.integers(0, 5))
        if op == 0:
            pool.append(unary[int(rng.integers(0, len(unary)))](a))
        elif op == 1:
            pool.append(a + b)
        elif op == 2:
            pool.append(a * b)
        elif op == 3:
            pool.append(ca.dot(a, b) * a)
        else:
            pool.append(ca.fmax(a, 0.1) - b)
    outputs = [pool[int(j)] for j in rng.integers(4, len(pool), 3)]
    return ca.Function("f", [x], [ca.vertcat(*outputs), ca.sum1(pool[-1])])


def _compiler() -> str:
    gcc = shutil.which("gcc")
    if gcc is None:
        if os.environ.get("CI"):
            pytest.fail("gcc is missing in CI")
        pytest.skip("gcc is not installed")
    return gcc


def _run_kernel(gcc: str, f: ca.Function, x: np.ndarray, folder: Path) -> tuple[list, int]:
    """(outputs of the packed kernel, the packed size): the kernel compiled with its work
    array malloc'ed at exactly the packed size, under AddressSanitizer if it links."""
    code, name, sz_w = kernel.casadi_kernel(f)
    n_out = [int(f.nnz_out(j)) for j in range(f.n_out())]
    inputs = ", ".join(float(v).hex() for v in x)
    results = "\n".join(f"    res[{j}] = out + {sum(n_out[:j])};" for j in range(f.n_out()))
    source = folder / f"{name}.c"
    source.write_text(
        f"""#include <math.h>
#include <stdio.h>
#include <stdlib.h>
typedef double casadi_real;
typedef int casadi_int;

{code}
static const casadi_real x[{x.size}] = {{{inputs}}};

int main(void)
{{
    const casadi_real *arg[{max(1, int(f.sz_arg()))}];
    casadi_real *res[{max(1, int(f.sz_res()))}];
    casadi_real out[{sum(n_out)}];
    casadi_int iw[{max(1, int(f.sz_iw()))}];
    casadi_real *w = malloc(sizeof(casadi_real) * {max(1, sz_w)});
    int i;
    arg[0] = x;
{results}
    if (w == 0 || {name}(arg, res, iw, w, 0) != 0) {{
        return 1;
    }}
    for (i = 0; i < {sum(n_out)}; ++i) {{
        printf("%a\\n", out[i]);
    }}
    free(w);
    return 0;
}}
"""
    )
    exe = folder / name
    base = [gcc, "-std=c99", "-O1", "-g", str(source), "-lm", "-o", str(exe)]
    asan = subprocess.run(
        [*base, "-fsanitize=address", "-fno-omit-frame-pointer"], capture_output=True, text=True
    )
    if asan.returncode != 0:
        subprocess.run(base, check=True)
    run = subprocess.run([str(exe)], capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    return [float.fromhex(v) for v in run.stdout.split()], sz_w


@pytest.mark.parametrize("seed", range(6))
def test_packed_kernel_computes_what_the_vm_computes(seed, tmp_path):
    gcc = _compiler()
    f = random_graph(seed)
    x = np.random.default_rng(100 + seed).uniform(-2, 2, 24)
    got, sz_w = _run_kernel(gcc, f, x, tmp_path)
    want = np.concatenate([np.asarray(v).ravel() for v in f(x)])
    np.testing.assert_allclose(got, want, rtol=1e-13, atol=1e-13)
    assert sz_w <= int(f.sz_w())


def test_packing_shrinks_the_vm_layout(tmp_path):
    """Input slices read in place leave holes in the VM's layout; the packed C uses a
    fraction of it (here 20 of 81 reals) and still computes the same."""
    gcc = _compiler()
    x = ca.MX.sym("x", 30)
    a, b, c = x[0:10], x[10:20], x[20:30]
    u = ca.sin(a) * b
    v = u + c
    y = ca.vertcat(ca.dot(u, v), ca.cos(v) * v * a, ca.exp(b) - c)
    f = ca.Function("f", [x], [y])
    values = np.linspace(-1, 1, 30)
    got, sz_w = _run_kernel(gcc, f, values, tmp_path)
    np.testing.assert_allclose(got, np.asarray(f(values)).ravel(), rtol=1e-13, atol=1e-13)
    assert sz_w < int(f.sz_w()) / 2
