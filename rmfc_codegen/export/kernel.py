"""CasADi's C of the embedded step, reduced to one self-contained static kernel.

Owns no equation: the step's mathematics is `step.embedded_step`. `casadi_kernel` runs
CasADi's CodeGenerator on it and keeps only the kernel and the helpers it calls: the API
wrappers, the checkout/release bookkeeping, the sparsity tables and the zero table are
dropped, the NULL-input guards go (`ctext.kernel_fixups`), the work slots are packed by
live range (`packing.pack_work`), comments are stripped and every kept definition is made
static (`ctext.make_static`).
"""

from __future__ import annotations

import re

import casadi as ca

from rmfc_codegen.export.ctext import (
    ExportError,
    annotate_helper,
    fixed_item,
    function_item,
    identifiers,
    is_kernel,
    make_static,
    prefix_macros,
    reachable_items,
    render,
    split_top_level,
    tokenize,
    uncommented,
)
from rmfc_codegen.export.packing import pack_work


def casadi_kernel(step: ca.Function) -> tuple[str, str, int]:
    """(C definitions, kernel name, reals of work) of `step`, reduced to what its
    evaluation needs (the work as `pack_work` lays it out).

    Generated in double with `int` indices; the API wrappers, the checkout/release
    bookkeeping, the sparsity tables and the zero table are dropped, and every kept
    definition is made static.
    """
    cg = ca.CodeGenerator(
        "rmfc_kernel",
        {"with_header": False, "casadi_int": "int", "casadi_real": "double", "verbose": True},
    )
    cg.add(step)
    items = split_top_level(tokenize(cg.dump()))
    wrapper = next((it for it in items if it.is_function and it.name == step.name()), None)
    if wrapper is None:
        raise ExportError(f"CasADi output has no function {step.name()!r}")
    kernels = sorted(n for n in wrapper.identifiers if re.fullmatch(r"casadi_f\d+", n))
    if len(kernels) != 1:
        raise ExportError(f"wrapper {step.name()!r} calls {kernels}, expected one kernel")
    kernel = kernels[0]
    # Fix the kernels first: their NULL guards are what references the zero table. The
    # step's kernel gets its work slots packed (its `/* #k */` instruction comments, from
    # verbose, tell which statements use which slot); then every comment goes.
    items = [fixed_item(it) for it in items]
    sz_w = int(step.sz_w())
    for k, it in enumerate(items):
        if it.is_function and it.name == kernel:
            text, sz_w = pack_work(step, render(it.tokens))
            items[k] = function_item(text)
    items = [uncommented(it) if it.is_function else it for it in items]
    parts = [
        make_static(render(it.tokens).strip() if is_kernel(it) else annotate_helper(it))
        for it in reachable_items(items, [kernel])
    ]
    code = "\n\n".join(parts) + "\n"
    left = identifiers(code)
    if "casadi_zeros" in left:
        raise ExportError("the kernel still reads casadi_zeros: CasADi's NULL guard changed")
    macros = {it.name for it in items if it.is_pp and it.name}
    missing = sorted((left & macros) - {"casadi_real", "casadi_int"} - prefix_macros(items))
    if missing:
        raise ExportError(f"the kernel uses CasADi macros {missing}: not supported")
    return code, kernel, sz_w
