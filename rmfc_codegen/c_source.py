"""CasADi's C for the generated Functions, post-processed, and the text around it: the
calling facts of each function (`function_spec`, `work_sizes`), the cffi declarations
(`cdef_source`) and the banner. No equations: the C computes what the Functions do.

Post-processing keeps the C small, fast and warning-free under `gcc -std=c99 -Wall -Wextra
-pedantic`: CasADi's `casadi_zeros[n_x]` table (a fallback for NULL input pointers; 750 kB at
n = 3) is dropped, so every input pointer must be non-NULL (our callers always pass all of
them); unused `iw`, `w`, `mem` parameters get `(void)` casts; CasADi's runtime helpers become
`static inline` and fmax/fmin comparisons instead of libm calls (both for vectorisation).
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from dataclasses import replace

import casadi as ca
import numpy as np

from rmfc_codegen import __version__
from rmfc_codegen.c_model import GENERATOR_VERSION, FunctionSpec, GenerateOptions, Layout
from rmfc_codegen.errors import GenerateError


def dependency_span(f: ca.Function, n_x: int) -> tuple[int, int]:
    """(first, last + 1) of the entries of input 0 that output 0 of `f` structurally depends
    on (the whole of x if that cannot be told)."""
    try:
        deps = np.asarray(f.sparsity_jac(0, 0).get_col(), dtype=int)
    except RuntimeError:
        return 0, n_x
    if deps.size == 0:
        return 0, 0
    return int(deps.min()), int(deps.max()) + 1


def function_spec(f: ca.Function) -> FunctionSpec:
    for i in range(f.n_in()):
        if not f.sparsity_in(i).is_dense():
            raise GenerateError(f"{f.name()}: input {f.name_in(i)} must be dense")
    for i in range(f.n_out()):
        if not f.sparsity_out(i).is_dense():
            raise GenerateError(f"{f.name()}: output {f.name_out(i)} must be dense")
    return FunctionSpec(
        name=f.name(),
        nnz_in=tuple(f.nnz_in(i) for i in range(f.n_in())),
        nnz_out=tuple(f.nnz_out(i) for i in range(f.n_out())),
        sz_arg=int(f.sz_arg()),
        sz_res=int(f.sz_res()),
        sz_iw=int(f.sz_iw()),
        sz_w=int(f.sz_w()),
        n_instructions=int(f.n_instructions()),
    )


# --- C text ----------------------------------------------------------------------------------

_ZEROS_DECL = re.compile(r"static const casadi_real casadi_zeros\[\d+\] = \s*\{0\.\};\n\n?")
# (also `arg[i] ? arg[i]+offset : casadi_zeros`, a mapaccum stepping through its inputs)
_ZEROS_USE = re.compile(r"(arg\[\d+\]) \? (\1(?:\+\d+)?) : casadi_zeros")
_WORKER_SIG = re.compile(
    r"(static int casadi_f\d+\(const casadi_real\*\* arg, casadi_real\*\* res, casadi_int\* iw, "
    r"casadi_real\* w, int mem\) \{\n)"
)
_RELEASE_SIG = re.compile(r"(CASADI_SYMBOL_EXPORT void \w+_release\(int mem\) \{\n)")


def strip_zeros_table(text: str) -> str:
    """Drop CasADi's NULL-input fallback table `casadi_zeros` (and its uses); callers then
    must pass every input. Left alone if the table is used in any other way."""
    stripped = _ZEROS_USE.sub(r"\2", text)
    stripped = _ZEROS_DECL.sub("", stripped)
    stripped = stripped.replace("#define casadi_zeros CASADI_PREFIX(zeros)\n", "")
    return text if "casadi_zeros" in stripped else stripped


def inline_minmax(text: str) -> str:
    """Replace the libm calls in CasADi's `casadi_fmax`/`casadi_fmin` helpers by comparisons
    with the same results (NaN operands ignored, as C99's fmax/fmin do; only the sign of a
    zero result may differ). A libm call per element keeps gcc from vectorising the loop
    around it: this alone halves the projection's cost at -O3."""
    text = text.replace("  return fmax(x, y);\n", "  return (x > y || y != y) ? x : y;\n")
    return text.replace("  return fmin(x, y);\n", "  return (x < y || y != y) ? x : y;\n")


_WORK = re.compile(
    r"CASADI_SYMBOL_EXPORT int (\w+)_work\(casadi_int \*sz_arg, casadi_int\* sz_res, "
    r"casadi_int \*sz_iw, casadi_int \*sz_w\) \{\n"
    r"  if \(sz_arg\) \*sz_arg = (\d+);\n  if \(sz_res\) \*sz_res = (\d+);\n"
    r"  if \(sz_iw\) \*sz_iw = (\d+);\n  if \(sz_w\) \*sz_w = (\d+);"
)


def work_sizes(text: str) -> dict[str, tuple[int, int, int, int]]:
    """(sz_arg, sz_res, sz_iw, sz_w) of each exported function, as the generated C states
    them (they can differ from the Function's own, which describe the virtual machine)."""
    return {m[1]: (int(m[2]), int(m[3]), int(m[4]), int(m[5])) for m in _WORK.finditer(text)}


def with_c_work(spec: FunctionSpec, sizes: Mapping[str, tuple[int, int, int, int]]) -> FunctionSpec:
    """`spec` with work sizes large enough for both the VM's and the C's needs."""
    if spec.name not in sizes:
        raise GenerateError(f"no {spec.name}_work in the generated C")
    arg, res, iw, w = sizes[spec.name]
    return replace(
        spec,
        sz_arg=max(spec.sz_arg, arg),
        sz_res=max(spec.sz_res, res),
        sz_iw=max(spec.sz_iw, iw),
        sz_w=max(spec.sz_w, w),
    )


_HELPER_DEF = re.compile(r"^(casadi_real|casadi_int|void|int) (casadi_\w+\()", re.MULTILINE)


def static_helpers(text: str) -> str:
    """Give CasADi's runtime helpers (casadi_fmax, casadi_dot, ...) internal linkage. As
    global functions in a -fPIC library gcc may not inline them (they could be interposed),
    and a call per element keeps the loops around them scalar; `static inline` also keeps
    -Wunused-function quiet for a helper the file does not use."""
    return _HELPER_DEF.sub(r"static inline \1 \2", text)


def silence_unused(text: str) -> str:
    """(void)-cast the parameters CasADi's worker functions may not use (-Wunused-parameter)."""
    text = _WORKER_SIG.sub(r"\1  (void)arg; (void)res; (void)iw; (void)w; (void)mem;\n", text)
    return _RELEASE_SIG.sub(r"\1  (void)mem;\n", text)


def casadi_source(functions: Mapping[str, ca.Function], options: GenerateOptions) -> str:
    """CasADi's C for `functions` (no header, no main), post-processed (module docstring)."""
    cg = ca.CodeGenerator(
        options.prefix,
        {"with_header": False, "verbose": False, "casadi_int": options.casadi_int},
    )
    for f in functions.values():
        cg.add(f)
    text = cg.dump()
    if not options.keep_zeros_table:
        text = strip_zeros_table(text)
    return silence_unused(static_helpers(inline_minmax(text)))


def cdef_source(prefix: str, keys: tuple[str, ...], casadi_int: str) -> str:
    """cffi declarations of the entry points (casadi_real is double; casadi_int as given)."""
    ci = casadi_int
    lines = []
    for key in keys:
        f = f"{prefix}_{key}"
        lines += [
            f"int {f}(const double** arg, double** res, {ci}* iw, double* w, int mem);",
            f"int {f}_work({ci}* sz_arg, {ci}* sz_res, {ci}* sz_iw, {ci}* sz_w);",
        ]
    lines += [
        f"{ci} {prefix}_drive_work_size(void);",
        f"{ci} {prefix}_drive_iwork_size(void);",
        f"{ci} {prefix}_record_width(void);",
        f"{ci} {prefix}_drive(double* x, double t0, double h, {ci} k0, {ci} n_steps, "
        f"const double* noise, {ci} n_noise, {ci} steps_per_noise, const double* p, "
        f"{ci} output_every, int record_end, double* out, double* box_max, double* work, "
        f"{ci}* iwork);",
    ]
    return "\n".join(lines) + "\n"


def banner(prefix: str, lay: Layout, specs: Mapping[str, FunctionSpec]) -> str:
    """A comment naming what the file holds (data only: no dates, hosts or paths)."""
    sizes = ", ".join(f"{s.name} ({s.n_instructions} MX instructions)" for s in specs.values())
    return (
        f"/* Generated by rmfc-codegen {__version__} (generator {GENERATOR_VERSION}), "
        f"CasADi {ca.__version__}.\n"
        f"   Closed loop of {lay.n} joints, {lay.n_x} states. Entry points: {sizes},\n"
        f"   {prefix}_drive. Every input pointer must be non-NULL. */\n"
    )
