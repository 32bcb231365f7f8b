"""C text transformations: a C tokeniser and the rewrites applied to CasADi's C.

Owns no equation; it changes how the C is written, never what it computes, except where a
docstring says so (`HELPER_BODIES`: fmin/fmax as comparisons, which differ only for NaN).
- `tokenize` / `render`: C source as tokens (preprocessor lines, comments, string and char
  literals, numbers, identifiers, operators) and back, exactly;
- `split_top_level` / `reachable_items`: top-level items by brace matching, and the
  definitions a root needs, transitively (to keep only the kernel and its helpers);
- `kernel_fixups`, `make_static`, `annotate_helper`, `uncommented`: a CasADi kernel made
  self-contained, warning-free, cppcheck-clean and of internal linkage;
- `to_single_precision`: `f` on every floating literal and the float version of every
  <math.h> call (CasADi's `casadi_real` option only changes a typedef);
- `c_literal` / `c_array`: constants (the static theta0 table, the default parameters)
  that read back as exactly the value rounded to the package's precision.
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np

from rmfc_codegen.export.options import DOUBLE_MATH


class ExportError(ValueError):
    """The CasADi output did not have the shape the post-processor relies on."""


# --- tokens -----------------------------------------------------------------------------------

_TOKEN = re.compile(
    r"""
    (?P<pp>^[ \t]*\#[^\n]*(?:\\\n[^\n]*)*)
  | (?P<nl>\n)
  | (?P<ws>[ \t\r\f\v]+)
  | (?P<comment>/\*.*?\*/|//[^\n]*)
  | (?P<str>"(?:\\.|[^"\\\n])*"|'(?:\\.|[^'\\\n])*')
  | (?P<num>\.?[0-9](?:[eEpP][+-]|[A-Za-z0-9_.])*)
  | (?P<id>[A-Za-z_][A-Za-z0-9_]*)
  | (?P<op>->|\+\+|--|<<=|>>=|<<|>>|&&|\|\||[-+*/%&|^<>!=]=|.)
    """,
    re.VERBOSE | re.MULTILINE | re.DOTALL,
)
_SPACE = ("ws", "nl", "comment")


@dataclass(frozen=True)
class Token:
    """One C token; `kind` is pp, nl, ws, comment, str, num, id or op."""

    kind: str
    text: str


def tokenize(source: str) -> list[Token]:
    """Split C source into tokens; joining their texts gives the source back exactly."""
    tokens, pos = [], 0
    while pos < len(source):
        m = _TOKEN.match(source, pos)
        if m is None:  # pragma: no cover - the `.` alternative matches any character
            raise ExportError(f"cannot tokenise C source at offset {pos}")
        tokens.append(Token(m.lastgroup or "op", m.group()))
        pos = m.end()
    return tokens


def render(tokens: Iterable[Token]) -> str:
    """Source text of tokens."""
    return "".join(tok.text for tok in tokens)


def _significant(tokens: Sequence[Token]) -> list[Token]:
    return [tok for tok in tokens if tok.kind not in _SPACE]


def identifiers(source: str) -> set[str]:
    """Every identifier of C source (outside comments, strings and preprocessor lines)."""
    return {tok.text for tok in tokenize(source) if tok.kind == "id"}


# --- top-level items --------------------------------------------------------------------------


@dataclass(frozen=True)
class TopItem:
    """One top-level item of a C file: a preprocessor line, or a declaration/definition."""

    tokens: tuple[Token, ...]
    name: str | None
    is_function: bool
    is_pp: bool

    @property
    def identifiers(self) -> set[str]:
        return {tok.text for tok in self.tokens if tok.kind == "id"}


def split_top_level(tokens: Sequence[Token]) -> list[TopItem]:
    """Group tokens into top-level items by brace matching; comments between items drop."""
    items: list[TopItem] = []
    current: list[Token] = []
    depth = 0
    initializer = False
    for tok in tokens:
        if depth == 0 and not current and tok.kind in _SPACE:
            continue
        if depth == 0 and tok.kind == "pp":
            items.append(make_item([tok], is_pp=True))
            continue
        current.append(tok)
        if tok.kind != "op":
            continue
        if tok.text == "=" and depth == 0:
            initializer = True
        elif tok.text == "{":
            depth += 1
        elif tok.text == "}":
            depth -= 1
            if depth == 0 and not initializer:
                items.append(make_item(current, is_pp=False, is_function=True))
                current, initializer = [], False
        elif tok.text == ";" and depth == 0:
            items.append(make_item(current, is_pp=False))
            current, initializer = [], False
    if _significant(current):
        raise ExportError("unterminated top-level item at the end of the CasADi source")
    return items


def make_item(tokens: list[Token], is_pp: bool, is_function: bool = False) -> TopItem:
    """The item of `tokens`, named by its `#define` or by the last identifier before its
    first `(`, `[`, `=` or `;`."""
    if is_pp:
        m = re.match(r"\s*#\s*define\s+([A-Za-z_]\w*)", tokens[0].text)
        return TopItem(tuple(tokens), m.group(1) if m else None, False, True)
    sig = _significant(tokens)
    name = None
    for k, tok in enumerate(sig):
        if tok.kind == "op" and tok.text in ("(", "[", "=", ";"):
            ids = [t for t in sig[:k] if t.kind == "id"]
            name = ids[-1].text if ids else None
            break
    return TopItem(tuple(tokens), name, is_function, False)


def function_item(text: str) -> TopItem:
    """A function definition's text as its item."""
    return make_item(tokenize(text), is_pp=False, is_function=True)


def reachable_items(items: Sequence[TopItem], roots: Iterable[str]) -> list[TopItem]:
    """The definitions `roots` need, transitively, in their original order."""
    by_name = {it.name: it for it in items if it.name is not None and not it.is_pp}
    keep: set[str] = set()
    todo = list(roots)
    while todo:
        name = todo.pop()
        if name in keep or name not in by_name:
            continue
        keep.add(name)
        todo.extend(by_name[name].identifiers - keep)
    return [it for it in items if not it.is_pp and it.name in keep]


def is_kernel(item: TopItem) -> bool:
    """A CasADi kernel function (casadi_f0, casadi_f1, ...)."""
    return item.is_function and re.fullmatch(r"casadi_f\d+", item.name or "") is not None


def prefix_macros(items: Sequence[TopItem]) -> set[str]:
    """Names CasADi maps through CASADI_PREFIX (harmless: the kernel is static)."""
    return {
        it.name for it in items if it.is_pp and it.name and "CASADI_PREFIX(" in it.tokens[0].text
    }


# --- CasADi's kernels and helpers -------------------------------------------------------------


def kernel_fixups(text: str) -> str:
    """Make a CasADi kernel self-contained and warning-free.

    - `arg[k] ? arg[k] : casadi_zeros` (and `arg[k] ? arg[k][0] : 0`) guard against NULL
      inputs with a zero table as long as the largest input (10 kB of Cortex-M4 flash at
      n = 2, codegen-facts); NAME_step always passes every input, so the guard goes and the
      table is no longer referenced (casadi_kernel checks that).
    - A switch's `arg[k] ? casadi_to_int(*arg[k]) : 0` becomes `(casadi_int)(*arg[k])`, and
      a one-entry pointer loop into a scalar local becomes an assignment (cppcheck).
    - Parameters the kernel does not use get a `(void)` cast (CasADi's output warns under
      -Wextra on iw, w and mem).
    """
    text = re.sub(
        r"arg\[(\d+)\]\s*\?\s*(arg\[\1\](?:\[\d+\])?)\s*:\s*(?:casadi_zeros|0)\b", r"\2", text
    )
    # A switch's condition (casadi_to_int is a macro of the dropped CasADi preamble).
    text = re.sub(
        r"arg\[(\d+)\]\s*\?\s*casadi_to_int\(\*arg\[\1\]\)\s*:\s*0\b",
        r"(casadi_int)(*arg[\1])",
        text,
    )
    text = re.sub(_ONE_ENTRY_COPY, _one_entry_assignment, text)
    head, brace, body = text.partition("{")
    params = re.findall(r"(\w+)\s*[,)]", head)
    unused = [p for p in params if not re.search(rf"\b{p}\b", body)]
    if unused:
        body = "\n  " + " ".join(f"(void){p};" for p in unused) + body
    return head + brace + body


# CasADi reads one entry of a vector into a scalar local through a pointer loop; cppcheck
# takes the local for uninitialised (uninitvar, a false positive): write it as the assignment.
_ONE_ENTRY_COPY = re.compile(
    r"for \(rr=\(&(w\d+)\), cs=(\w+)\+(\d+); cs!=\2\+(\d+); cs\+=1\) \*rr\+\+ = \*cs;"
)


def _one_entry_assignment(m: re.Match) -> str:
    if int(m.group(4)) != int(m.group(3)) + 1:
        return m.group(0)
    return f"{m.group(1)} = {m.group(2)}[{m.group(3)}];"


def fixed_item(item: TopItem) -> TopItem:
    """`kernel_fixups` applied to a CasADi kernel function; any other item unchanged."""
    if not is_kernel(item):
        return item
    return function_item(kernel_fixups(render(item.tokens).strip()))


def uncommented(item: TopItem) -> TopItem:
    """A function without its comments (and without the lines that held only a comment)."""
    text = render(tok for tok in item.tokens if tok.kind != "comment")
    return function_item("\n".join(line for line in text.split("\n") if line.strip()))


def make_static(text: str) -> str:
    """Give a kept CasADi definition internal linkage, so that two exported packages link
    into one program and `nm` shows only the package's own API."""
    text = text.lstrip()
    return text if text.startswith("static") else "static " + text


# CasADi's fmin/fmax helpers call <math.h> fmin/fmax: an out-of-line libm call per element
# at -O2 (about a quarter of the step, measured). The comparison forms inline and differ only
# for NaN operands: fmax(0, NaN) is 0, `0 > NaN ? 0 : NaN` is NaN, so in the projection
# (where CasADi passes the vector operand second) a NaN propagates to z_next and the step's
# finiteness check rejects it instead of committing a masked value.
HELPER_BODIES = {
    "casadi_fmax": "return x>y ? x : y;",
    "casadi_fmin": "return x<y ? x : y;",
}


def annotate_helper(item: TopItem) -> str:
    """A CasADi runtime helper's text, its C89-style counter declarations marked for
    cppcheck: it suggests moving `casadi_int i;` into the `if` block that uses it
    (variableScope, a style hint, not a defect); CasADi's own code is kept as written.
    fmin/fmax get the bodies of `HELPER_BODIES`."""
    text = render(item.tokens).strip()
    if not item.is_function:
        return text
    if item.name in HELPER_BODIES:
        head = text.partition("{")[0]
        if not re.search(r"\(\s*casadi_real x\s*,\s*casadi_real y\s*\)", head):
            raise ExportError(f"unexpected signature of {item.name}: {head.strip()}")
        text = f"{head.rstrip()} {{ {HELPER_BODIES[item.name]} }}"
    return re.sub(
        r"^(\s*)(casadi_int [\w, ]+;)$",
        r"\1/* cppcheck-suppress variableScope ; CasADi helper, kept as written */\n\1\2",
        text,
        flags=re.MULTILINE,
    )


# --- precision and constants ------------------------------------------------------------------


def to_single_precision(source: str) -> str:
    """Rewrite C source to true single precision: `f` on every floating literal, and the float
    version of every <math.h> call. Raises ExportError if a `double` survives."""
    tokens = tokenize(source)
    out = []
    for k, tok in enumerate(tokens):
        if tok.kind == "num" and is_floating_literal(tok.text):
            out.append(Token("num", tok.text + "f"))
        elif tok.kind == "id" and tok.text in DOUBLE_MATH and _next_text(tokens, k) == "(":
            out.append(Token("id", tok.text + "f"))
        elif tok.kind == "id" and tok.text == "double":
            raise ExportError("`double` in the kernel: cannot make it single precision")
        else:
            out.append(tok)
    return render(out)


def is_floating_literal(text: str) -> bool:
    """A decimal floating constant without suffix (hex and integer constants are left)."""
    low = text.lower()
    if low.startswith("0x") or low[-1] in "fl":
        return False
    return "." in low or "e" in low


def _next_text(tokens: Sequence[Token], k: int) -> str | None:
    for tok in tokens[k + 1 :]:
        if tok.kind not in _SPACE:
            return tok.text
    return None


def c_literal(value: float, precision: str) -> str:
    """A C constant that reads back as exactly `value` rounded to the given precision."""
    if not np.isfinite(value):
        raise ExportError(f"non-finite constant {value!r} cannot be embedded")
    if precision == "float":
        text, suffix = f"{float(np.float32(value)):.9g}", "f"
    else:
        text, suffix = repr(float(value)), ""
    if not any(c in text for c in ".e"):
        text += ".0"
    return text + suffix


def c_array(values: Sequence[float], precision: str, per_line: int = 4) -> str:
    """Comma-separated literals, `per_line` to a line, indented for an initialiser."""
    lits = [c_literal(v, precision) for v in values]
    lines = [", ".join(lits[k : k + per_line]) for k in range(0, len(lits), per_line)]
    return "    " + ",\n    ".join(lines)
