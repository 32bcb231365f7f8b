"""The work array of the exported kernel, packed by live range: `pack_work`.

Owns no equation; it decides where in NAME_state.w each vector of the step lives, never what
is computed there. CasADi sizes the work for its virtual machine, which keeps a slot for
every input and input slice that the generated C reads in place (`wr` pointers) and
recycles those slots for real vectors, so the kernel's vector slots (declared
`*wNN=w+OFFSET`) sit in a layout with holes and keep apart vectors that are never live
together in C. Here each slot's live ranges are read off the instruction list and the
kernel's own statements (`live_ranges`), its size off the instruction list (`slot_sizes`),
and the slots are placed first-fit (`first_fit`): two slots share memory only if no range
of one overlaps a range of the other (closed ranges of instruction numbers).
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence

import casadi as ca

Ranges = Sequence[tuple[int, int]]  # closed ranges [first, last] of instruction numbers

_SLOT = re.compile(r"\*w(\d+)=w\+(\d+)")  # a vector slot's declaration in a CasADi kernel


def overlap(mine: Ranges, theirs: Ranges) -> bool:
    """True if some closed range of `mine` meets some closed range of `theirs`."""
    return any(a <= d and c <= b for a, b in mine for c, d in theirs)


def first_fit(sizes: Mapping[int, int], ranges: Mapping[int, Ranges], base: int) -> dict[int, int]:
    """Slot -> offset: slots in order of their first range's start (then index), each at the
    lowest offset >= base where it meets no placed slot whose ranges overlap its own."""
    placed: list[tuple[int, int, Ranges]] = []  # (offset, size, ranges)
    offsets: dict[int, int] = {}
    for index in sorted(sizes, key=lambda i: (ranges[i][0][0], i)):
        size, mine = sizes[index], ranges[index]
        clashes = [(o, sz) for o, sz, theirs in placed if overlap(mine, theirs)]
        offset = base
        while any(offset < o + sz and o < offset + size for o, sz in clashes):
            offset = min(o + sz for o, sz in clashes if o + sz > offset)
        placed.append((offset, size, mine))
        offsets[index] = offset
    return offsets


def pack_work(step: ca.Function, kernel_text: str) -> tuple[str, int]:
    """(kernel text with its work slots re-placed, reals of `w` the kernel then uses).

    The statements between the `/* #k */` comments of CasADi's verbose output are
    instruction k; each must name only slots that instruction k reads or writes, else the
    layout is not understood. The slots go first-fit above the scratch of called kernels
    (`w` itself, below the lowest slot). Anything unexpected leaves the text as it is and
    returns a safe size (the slots' extent, else sz_w). tests/test_export.py runs the
    example under AddressSanitizer and compares every step with the CasADi VM.
    """
    sz_w = int(step.sz_w())
    slots = {int(a): int(b) for a, b in _SLOT.findall(kernel_text)}
    head, brace, body = _SLOT.sub("", kernel_text).partition("{")
    decl_end = body.find("/* #0:")
    bare = len(re.findall(r"\bw\b", body))
    passed = len(re.findall(r"\bcasadi_f\d+\([^()]*\bw\b[^()]*\)", body))
    if not slots or bare != passed or "casadi_real* w" not in head or decl_end < 0:
        return kernel_text, sz_w
    sizes = slot_sizes(step)
    if any(index not in sizes for index in slots):
        return kernel_text, sz_w
    extent = min(sz_w, max(offset + sizes[index] for index, offset in slots.items()))
    pieces = re.split(r"/\* #(\d+): .*? \*/", body[decl_end:])
    touched = slot_uses(step)
    named: dict[int, set[int]] = {}  # instruction -> the slots its C statements name
    for number, code in zip(pieces[1::2], pieces[2::2], strict=True):
        k = int(number)
        named[k] = {int(x) for x in re.findall(r"\bw(\d+)\b", code)} & set(slots)
        if not named[k] <= touched.get(k, set()):  # (other wNN are scalar locals)
            return kernel_text, extent
    ranges = live_ranges(step, named)
    for index in set(slots) - set(ranges):  # declared but never named: keep it apart
        ranges[index] = [(0, step.n_instructions())]
    mine = {index: sizes[index] for index in slots}
    offsets = first_fit(mine, ranges, base=min(slots.values()))  # called kernels' scratch below
    need = max(offsets[index] + size for index, size in mine.items())
    if need >= extent:
        return kernel_text, extent
    text = _SLOT.sub(lambda m: f"*w{m.group(1)}=w+{offsets[int(m.group(1))]}", kernel_text)
    return text, need


def slot_uses(step: ca.Function) -> dict[int, set[int]]:
    """Instruction -> the work slots it reads or writes."""
    out: dict[int, set[int]] = {}
    for k in range(step.n_instructions()):
        op = step.instruction_id(k)
        reads = [] if op == ca.OP_INPUT else step.instruction_input(k)
        writes = [] if op == ca.OP_OUTPUT else step.instruction_output(k)
        out[k] = {i for i in (*reads, *writes) if i >= 0}
    return out


def live_ranges(step: ca.Function, named: dict[int, set[int]]) -> dict[int, list[tuple[int, int]]]:
    """Slot -> the instruction ranges over which it holds a value in C: a range opens where
    an instruction writes the slot without reading it and closes at its last reader,
    counting only the instructions whose C names the slot (`named`; a VM slot that holds
    an input slice is a `wr` pointer in C, no storage)."""
    slots = set().union(*named.values()) if named else set()
    ranges: dict[int, list[tuple[int, int]]] = {}
    for k in range(step.n_instructions()):
        op = step.instruction_id(k)
        reads = set() if op == ca.OP_INPUT else set(step.instruction_input(k))
        writes = set() if op == ca.OP_OUTPUT else set(step.instruction_output(k))
        for i in (reads | writes) & named.get(k, set()):
            if i in writes and i not in reads or i not in ranges:
                ranges.setdefault(i, []).append((k, k))
            else:
                ranges[i][-1] = (ranges[i][-1][0], k)
    for i in slots - set(ranges):  # pragma: no cover - every named slot got a range
        ranges[i] = [(0, step.n_instructions())]
    return ranges


def slot_sizes(step: ca.Function) -> dict[int, int]:
    """Work index -> the largest number of nonzeros any instruction of `step` keeps there."""
    sizes: dict[int, int] = {}
    for k in range(step.n_instructions()):
        op = step.instruction_id(k)
        if op == ca.OP_OUTPUT:
            continue
        if op == ca.OP_INPUT:
            nnz = [step.nnz_in(step.instruction_input(k)[0])]
        elif op == ca.OP_CALL:
            fn = step.instruction_MX(k).which_function()
            nnz = [fn.nnz_out(j) for j in range(fn.n_out())]
        else:
            mx = step.instruction_MX(k)
            nnz = [mx.get_output(j).nnz() for j in range(mx.n_out())]
        for index, size in zip(step.instruction_output(k), nnz, strict=False):
            if index >= 0:
                sizes[index] = max(sizes.get(index, 0), size)
    return sizes
