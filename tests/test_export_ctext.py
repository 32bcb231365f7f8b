"""Tests of the C text transformations of the export (`rmfc_codegen.export.ctext`).

Property tests against independent computations: C source is generated from fragments that
each know their own single-precision rewrite, literals are read back by Python and by a C
compiler, and the top-level split is checked against the items it was built from.
"""

from __future__ import annotations

import os
import shutil
import struct
import subprocess

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rmfc_codegen.export import ctext
from rmfc_codegen.export.options import DOUBLE_MATH

MATH = sorted(DOUBLE_MATH)
# Identifiers that contain a math name but are not one (never rewritten, call or not).
LOOKALIKES = ["exp_x", "xexp", "sinus", "cosh2", "my_sqrt", "fabsf", "sinf", "powx", "_log"]


def _float_text(x: float, style: int) -> str:
    """A decimal floating literal of x in one of C's spellings (no suffix)."""
    if style == 0:
        return repr(x)  # 0.1, 1e-05, 1e+100
    if style == 1:
        return f"{x:.6e}".upper()  # 1.000000E-05
    text = f"{x:.3f}"  # 0.100, or `.5` / `1.` forms
    return text.rstrip("0") if "." in text else text + "."


finite = st.floats(min_value=0, max_value=1e300, allow_nan=False, allow_infinity=False)


@st.composite
def fragment(draw) -> tuple[str, str]:
    """(C text, the same text as to_single_precision must write it)."""
    kind = draw(st.integers(0, 9))
    name = draw(st.sampled_from(MATH))
    if kind == 0:  # a floating literal: `f` appended
        text = _float_text(draw(finite), draw(st.integers(0, 2)))
        return text, text + "f"
    if kind == 1:  # integer, hex, hex float, suffixed: unchanged
        text = draw(st.sampled_from(["10", "0", "7u", "0x1F", "0x1p3", "0x1e5", "3.f", "2.5L"]))
        return text, text
    if kind == 2:  # a math call, maybe with space before `(`: the float version
        space = draw(st.sampled_from(["", " ", "\t", " /* c */ "]))
        return f"{name}{space}(x)", f"{name}f{space}(x)"
    if kind == 3:  # a math name that is not called: unchanged
        return f"p = {name};", f"p = {name};"
    if kind == 4:  # a look-alike identifier, called or not: unchanged
        text = draw(st.sampled_from(LOOKALIKES)) + draw(st.sampled_from(["", "(1.5)"]))
        return text, text.replace("1.5", "1.5f")
    inner = f"{name}(1.5) + 2e3"
    if kind == 5:  # a string literal: unchanged
        return f'"{inner} \\" {name}("', f'"{inner} \\" {name}("'
    if kind == 6:  # a char literal: unchanged
        text = draw(st.sampled_from(["'('", "'e'", "'\\''", "'1'"]))
        return text, text
    if kind == 7:  # a block comment: unchanged
        return f"/* {inner} */", f"/* {inner} */"
    if kind == 8:  # a line comment: unchanged
        return f"// {inner}\n", f"// {inner}\n"
    return f"\n#define M(x) {inner}\n", f"\n#define M(x) {inner}\n"  # preprocessor: unchanged


separator = st.sampled_from([" ", "\n", " + ", ", ", ";\n", " * "])


@settings(max_examples=300, deadline=None)
@given(st.lists(st.tuples(fragment(), separator), min_size=1, max_size=20))
def test_single_precision_rewrites_exactly_the_floating_literals_and_math_calls(parts):
    source = "".join(text + sep for (text, _), sep in parts)
    expected = "".join(want + sep for (_, want), sep in parts)
    assert ctext.to_single_precision(source) == expected


@settings(max_examples=300, deadline=None)
@given(st.text(alphabet=st.sampled_from(list("ab_1.e+-*/\"'\\#(){};= \n\tx0f")), max_size=80))
def test_tokenize_round_trips_any_text(source):
    assert ctext.render(ctext.tokenize(source)) == source


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(fragment(), separator), min_size=1, max_size=10))
def test_identifiers_skip_comments_strings_and_directives(parts):
    """The identifiers of generated text are those of its code fragments only."""
    source = "".join(text + sep for (text, _), sep in parts)
    ids = ctext.identifiers(source)
    assert "M" not in ids  # only inside #define lines
    for (text, _), _sep in parts:
        if text.startswith(("/*", "//", '"')):
            continue
        for word in LOOKALIKES + MATH:
            if text.startswith(word + "(") or text.startswith(f"p = {word};"):
                assert word in ids


def test_double_cannot_be_made_single():
    with pytest.raises(ctext.ExportError, match="double"):
        ctext.to_single_precision("static double x = 1.0;")
    # ... but the word inside a comment or a string is not code
    assert ctext.to_single_precision('/* double */ s = "double";') == '/* double */ s = "double";'


@settings(max_examples=500, deadline=None)
@given(st.floats(allow_nan=False, allow_infinity=False, width=64))
def test_double_literal_reads_back_exactly(value):
    text = ctext.c_literal(value, "double")
    assert float(text) == value
    assert ctext.is_floating_literal(text) and [t.kind for t in ctext.tokenize(text)] in (
        ["num"],
        ["op", "num"],  # a leading minus is an operator token
    )


@settings(max_examples=500, deadline=None)
@given(st.floats(min_value=-3.4e38, max_value=3.4e38, allow_nan=False))
def test_float_literal_reads_back_as_the_float32_rounding(value):
    text = ctext.c_literal(value, "float")
    assert text.endswith("f") and ctext.is_floating_literal(text[:-1])
    assert np.float32(float(text[:-1])) == np.float32(value)


@pytest.mark.parametrize("value", [np.nan, np.inf, -np.inf])
def test_non_finite_constant_is_refused(value):
    with pytest.raises(ctext.ExportError, match="non-finite"):
        ctext.c_literal(value, "double")


@settings(max_examples=100, deadline=None)
@given(
    st.lists(st.floats(-1e6, 1e6, allow_nan=False), max_size=30),
    st.integers(1, 6),
    st.sampled_from(["double", "float"]),
)
def test_c_array_is_the_literals_in_rows(values, per_line, precision):
    text = ctext.c_array(values, precision, per_line)
    lines = text.split("\n")
    assert all(line.startswith("    ") for line in lines)
    assert all(len(line.split(", ")) <= per_line for line in lines)
    lits = [x for x in text.replace("\n", " ").replace(",", " ").split() if x]
    assert lits == [ctext.c_literal(v, precision) for v in values]


def test_literals_compile_to_the_same_bits(tmp_path):
    """A C compiler reads c_literal's text as the value numpy rounds to (double and float),
    including subnormals, the extremes and negative zero."""
    gcc = shutil.which("gcc")
    if gcc is None:
        if os.environ.get("CI"):
            pytest.fail("gcc is missing in CI")
        pytest.skip("gcc is not installed")
    rng = np.random.default_rng(5)
    values = [0.0, -0.0, 1.0, 0.1, -2.5e-3, 5e-324, 2.2250738585072014e-308, 1.7976931348623157e308]
    values += [1.4e-45, 1.2e-38, 3.4028234e38, 16777217.0, -1e-46]
    values += [float(v) for v in rng.normal(0, 1, 40) * 10.0 ** rng.integers(-40, 40, 40)]
    singles = [v for v in values if abs(v) < 3.4e38]
    doubles = ", ".join(ctext.c_literal(v, "double") for v in values)
    floats = ", ".join(ctext.c_literal(v, "float") for v in singles)
    source = tmp_path / "literals.c"
    source.write_text(
        f"""#include <stdio.h>
#include <string.h>
static const double d[] = {{{doubles}}};
static const float f[] = {{{floats}}};
int main(void)
{{
    unsigned long long u;
    unsigned int v;
    size_t i;
    for (i = 0; i < sizeof d / sizeof d[0]; ++i) {{
        memcpy(&u, &d[i], 8);
        printf("%016llx\\n", u);
    }}
    for (i = 0; i < sizeof f / sizeof f[0]; ++i) {{
        memcpy(&v, &f[i], 4);
        printf("%08x\\n", v);
    }}
    return 0;
}}
"""
    )
    exe = tmp_path / "literals"
    subprocess.run([gcc, "-std=c99", "-Wall", str(source), "-o", str(exe)], check=True)
    printed = subprocess.run([str(exe)], capture_output=True, text=True, check=True).stdout.split()
    want = [struct.pack(">d", v).hex() for v in values]
    want += [struct.pack(">f", np.float32(v)).hex() for v in singles]
    assert printed == want


@settings(max_examples=100, deadline=None)
@given(st.data())
def test_reachable_items_is_the_transitive_closure(data):
    """Random call graphs of functions and tables: the kept items are exactly those a
    breadth-first search of the graph reaches from the roots, in the file's order."""
    count = data.draw(st.integers(1, 8))
    calls = {k: data.draw(st.sets(st.integers(0, count - 1), max_size=3)) for k in range(count)}
    table = {k: data.draw(st.booleans()) for k in range(count)}
    parts = ["#include <math.h>", "#define CASADI_PREFIX(ID) rmfc_ ## ID"]
    for k in range(count):
        parts.append(f"static const int t{k}[2] = {{{k}, 1}};")
        body = " + ".join([f"g{j}(x)" for j in sorted(calls[k])] + ([f"t{k}[0]"] * table[k]))
        parts.append(f"/* g{k} */\nstatic int g{k}(int x) {{\n  return {body or 'x'};\n}}")
    items = ctext.split_top_level(ctext.tokenize("\n\n".join(parts) + "\n"))
    assert [it.name for it in items if it.is_pp] == [None, "CASADI_PREFIX"]
    roots = data.draw(st.sets(st.integers(0, count - 1), min_size=1, max_size=2))
    seen, todo = set(), list(roots)
    while todo:
        k = todo.pop()
        if k not in seen:
            seen.add(k)
            todo.extend(calls[k])
    want = []
    for k in range(count):
        want += [f"t{k}"] * (k in seen and table[k]) + [f"g{k}"] * (k in seen)
    kept = ctext.reachable_items(items, [f"g{k}" for k in roots])
    assert [it.name for it in kept] == want
    assert all(it.is_function == it.name.startswith("g") for it in kept)


KERNEL = """static int casadi_f0(const casadi_real** arg, casadi_real** res, casadi_int* iw, \
casadi_real* w, int mem) {
  casadi_real w0, w2, *w1=w+3;
  w0 = arg[0] ? arg[0][0] : 0;
  casadi_copy(arg[1] ? arg[1] : casadi_zeros, 3, w1);
  if (arg[2] ? casadi_to_int(*arg[2]) : 0) {
    for (rr=(&w2), cs=w1+1; cs!=w1+2; cs+=1) *rr++ = *cs;
    for (rr=(&w2), cs=w1+0; cs!=w1+2; cs+=1) *rr++ = *cs;
  }
  if (res[0]) res[0][0] = w0 + w2;
  return 0;
}"""


FIXED = """static int casadi_f0(const casadi_real** arg, casadi_real** res, casadi_int* iw, \
casadi_real* w, int mem) {
  (void)iw; (void)mem;
  casadi_real w0, w2, *w1=w+3;
  w0 = arg[0][0];
  casadi_copy(arg[1], 3, w1);
  if ((casadi_int)(*arg[2])) {
    w2 = w1[1];
    for (rr=(&w2), cs=w1+0; cs!=w1+2; cs+=1) *rr++ = *cs;
  }
  if (res[0]) res[0][0] = w0 + w2;
  return 0;
}"""


def test_kernel_fixups_drop_null_guards_and_silence_unused_parameters():
    """NULL guards go, a one-entry copy becomes an assignment (a two-entry one stays), and
    the parameters the body never names get a (void) cast."""
    fixed = ctext.kernel_fixups(KERNEL)
    assert fixed == FIXED
    item = ctext.fixed_item(ctext.function_item(KERNEL))
    assert ctext.render(item.tokens) == fixed and item.name == "casadi_f0"
    other = ctext.function_item("static int helper(int x) { return x ? x : 0; }")
    assert ctext.fixed_item(other) is other  # only kernels casadi_fNN are touched


def test_make_static_is_idempotent():
    once = ctext.make_static("\n  int f(void) { return 0; }")
    assert once == "static int f(void) { return 0; }"
    assert ctext.make_static(once) == once


def test_helpers_get_comparisons_and_cppcheck_marks():
    fmax = ctext.function_item(
        "casadi_real casadi_fmax(casadi_real x, casadi_real y) {\n  return fmax(x, y);\n}"
    )
    assert ctext.annotate_helper(fmax) == (
        "casadi_real casadi_fmax(casadi_real x, casadi_real y) { return x>y ? x : y; }"
    )
    copy = ctext.function_item(
        "void casadi_copy(const casadi_real* x, casadi_int n, casadi_real* y) {\n"
        "  casadi_int i;\n  if (y) {\n    for (i=0; i<n; ++i) *y++ = *x++;\n  }\n}"
    )
    marked = ctext.annotate_helper(copy)
    assert (
        "  /* cppcheck-suppress variableScope ; CasADi helper, kept as written */\n"
        "  casadi_int i;\n" in marked
    )
    bad = ctext.function_item("casadi_real casadi_fmin(float x, float y) { return x; }")
    with pytest.raises(ctext.ExportError, match="casadi_fmin"):
        ctext.annotate_helper(bad)


def test_uncommented_drops_comments_and_their_lines():
    item = ctext.function_item("int f(int x) {\n  /* #0: x */\n  return x; /* done */\n}")
    assert ctext.render(ctext.uncommented(item).tokens) == "int f(int x) {\n  return x; \n}"
