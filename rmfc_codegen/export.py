"""Embedded C export of the RMFC: `rmfc export-c` (issue 4).

The controller runs as firmware runs it: once per sample period Ts the caller passes the
measurement (qbar, qdbar) and the time t; `NAME_step` returns the torque for the period and
advances the controller's own state z = [qM; qdM; theta; vartheta] to t + Ts. The step is
`sampled_step` (the controller's own Functions composed: the reference of the tests and of
`rmfc sampled --controller casadi`), and the C is generated from `embedded_step`, the same
operations laid out for a small work array (same bits, tested); CasADi's C is post-processed
into a C99 package with no malloc, no mutable globals (every work array lives in the caller's
NAME_state, its slots packed by live range, `pack_work`) and nothing from libc beyond <math.h>.

Integration scheme over one period, measurement and torque held (zero-order hold):
- tau = control(xbar, qM, qdM, theta, vartheta, t) from the start-of-period state (eq. 15);
- the reference model (eq. 3), which does not depend on the adaptation, by classical RK4;
- theta and vartheta by forward Euler from the start-of-period values, i.e. with the same
  firing strengths, s_i and tau that produced the torque (a discrete-time adaptive law).

Single precision (`--precision float`) is produced from the double source by a tokenising
post-processor: floating literals get an `f` suffix and math calls map to their `f` versions
(CasADi's `casadi_real` option only changes a typedef, see shared/codegen-facts.md).
`python -m rmfc_codegen.export --update-generated` rewrites the committed `generated/` packages.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import re
import sys
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import casadi as ca
import numpy as np

import rmfc_codegen
from rmfc_codegen.build import projection
from rmfc_codegen.config import RULE_BASES, RMFCConfig, paper_config
from rmfc_codegen.fuzzy import firing_strengths, phi_term

DEFAULT_SAMPLE_TIME = 1e-3  # s: the paper's integration step and noise period
DEFAULT_PREFIX = "rmfc"
DEFAULT_SEED = 0  # seed of the random theta0 embedded in the package
PRECISIONS = ("double", "float")
THETA0_SOURCES = ("random", "nominal")  # paper Section V / Remark 4 (spec Section 6)
MAX_PREFIX_LENGTH = 31  # C99 guarantees 31 significant characters of external identifiers

# Status codes of NAME_init / NAME_step (documented in the generated README and header).
STATUS_CODES = (
    ("OK", 0, "success: tau_out holds the torque, the state advanced by one period"),
    ("ERR_INPUT", 1, "a measurement, the time or an initial value is NaN or infinite"),
    ("ERR_NONFINITE", 2, "the step would make tau or a controller state entry non-finite"),
    ("ERR_ARGUMENT", 3, "a NULL pointer, or a zeroed state never passed to NAME_init"),
)

# C99 keywords: a prefix may not be one of them (nor a <math.h> name, below).
C_KEYWORDS = frozenset(
    "auto break case char const continue default do double else enum extern float for goto "
    "if inline int long register restrict return short signed sizeof static struct switch "
    "typedef union unsigned void volatile while _Bool _Complex _Imaginary".split()
)

# Math functions of <math.h> with a float version `NAMEf`; CasADi emits the double ones.
DOUBLE_MATH = frozenset(
    "acos acosh asin asinh atan atan2 atanh cbrt ceil copysign cos cosh erf erfc exp exp2 "
    "expm1 fabs fdim floor fma fmax fmin fmod hypot ldexp lgamma log log10 log1p log2 pow "
    "remainder round sin sinh sqrt tan tanh tgamma trunc".split()
)


class ExportError(ValueError):
    """The CasADi output did not have the shape the post-processor relies on."""


@dataclass(frozen=True)
class ExportOptions:
    """Everything besides the arm that determines the exported bytes."""

    prefix: str = DEFAULT_PREFIX
    precision: str = "double"
    sample_time: float = DEFAULT_SAMPLE_TIME
    rule_base: str = "grid"
    seed: int = DEFAULT_SEED
    theta0: str = "random"  # "nominal": least-squares fit to the arm file's own model

    @property
    def theta0_text(self) -> str:
        """How theta0 was made, for the generated comments."""
        if self.theta0 == "nominal":
            return f"fitted to the arm's model (Remark 4), prior seed {self.seed}"
        return f"random, seed {self.seed} (paper Section V), clipped into the box"


# --- user input ------------------------------------------------------------------------------


def validate_prefix(prefix: object) -> str:
    """Return `prefix` if it is a safe C identifier: it names C symbols and file names, so
    only ASCII letters, digits and `_`, starting with a letter (no `_X` / `__` reserved
    names, no path separators), at most 31 characters, not a keyword or <math.h> name."""
    from rmfc_codegen.cli import UserError

    if not isinstance(prefix, str) or not re.fullmatch(r"[A-Za-z][A-Za-z0-9_]*", prefix):
        raise UserError(
            f"--prefix: {prefix!r} is not a C identifier (an ASCII letter, then letters, "
            "digits or _)"
        )
    if len(prefix) > MAX_PREFIX_LENGTH:
        raise UserError(f"--prefix: {len(prefix)} characters, at most {MAX_PREFIX_LENGTH}")
    if prefix in C_KEYWORDS or prefix in DOUBLE_MATH or prefix.rstrip("f") in DOUBLE_MATH:
        raise UserError(f"--prefix: {prefix!r} is a reserved C or <math.h> name")
    if prefix.lower().startswith("casadi"):
        raise UserError(f"--prefix: {prefix!r} would clash with the CasADi kernel's names")
    return prefix


def validate_options(options: ExportOptions) -> ExportOptions:
    """Check every option against its bound; return them (UserError names the option)."""
    from rmfc_codegen.cli import UserError

    validate_prefix(options.prefix)
    if options.precision not in PRECISIONS:
        raise UserError(f"--precision: {options.precision!r} is not one of {PRECISIONS}")
    if options.rule_base not in RULE_BASES:
        raise UserError(f"--rule-base: {options.rule_base!r} is not one of {RULE_BASES}")
    ts = options.sample_time
    if isinstance(ts, bool) or not isinstance(ts, float | int) or not 0 < ts <= 1.0:
        raise UserError(f"--sample-time: {ts!r} s must be a number in (0, 1] s")
    if isinstance(options.seed, bool) or not isinstance(options.seed, int) or options.seed < 0:
        raise UserError(f"--seed: {options.seed!r} must be a non-negative integer")
    if options.theta0 not in THETA0_SOURCES:
        raise UserError(f"--theta0: {options.theta0!r} is not one of {THETA0_SOURCES}")
    return options


# --- the sampled step as one CasADi Function --------------------------------------------------


def state_size(controller: object) -> int:
    """Entries of z = [qM; qdM; theta; vartheta]: 2n + n(2N+1) + n."""
    n = controller.n
    return 3 * n + n * controller.n_theta


def sampled_step(controller: object, sample_time: float) -> ca.Function:
    """step(z, xbar, t, theta0) -> (z_next, tau) over one sample period (module docstring).

    Built from the controller's public Functions (control, adaptation, reference), inlined
    into one flat MX graph; `cse` merges the firing strengths that control and adaptation
    both compute. This is the reference step; the exported C comes from `embedded_step`
    (its work array: 1.5k reals at N = 625 instead of this graph's 14k).
    """
    n, n_th = controller.n, controller.n * controller.n_theta
    z = ca.MX.sym("z", state_size(controller))
    xbar = ca.MX.sym("xbar", 2 * n)
    t = ca.MX.sym("t")
    theta0 = ca.MX.sym("theta0", n_th)
    qm, qdm = z[:n], z[n : 2 * n]
    theta, vartheta = z[2 * n : 2 * n + n_th], z[2 * n + n_th :]

    (tau,) = _inline(controller.control, xbar, qm, qdm, theta, vartheta, t)
    theta_dot, vartheta_dot = _inline(
        controller.adaptation, xbar, qm, qdm, theta, vartheta, t, tau, theta0
    )
    qm_next, qdm_next = rk4_reference(controller.reference, qm, qdm, t, sample_time)
    z_next = ca.vertcat(
        qm_next, qdm_next, theta + sample_time * theta_dot, vartheta + sample_time * vartheta_dot
    )
    return ca.Function(
        "step",
        [z, xbar, t, theta0],
        [z_next, tau],
        ["z", "xbar", "t", "theta0"],
        ["z_next", "tau"],
        {"cse": True},
    )


def _inline(f: ca.Function, *args: ca.MX) -> list[ca.MX]:
    """f(*args) expanded into the caller's graph (always_inline), not a call node."""
    return f.call(list(args), True, False)


def rk4_reference(
    reference: ca.Function, qm: ca.MX, qdm: ca.MX, t: ca.MX, h: float
) -> tuple[ca.MX, ca.MX]:
    """One classical RK4 step of the reference model (qM, qdM)' = reference(qM, qdM, t)."""
    k1 = _inline(reference, qm, qdm, t)
    k2 = _inline(reference, qm + h / 2 * k1[0], qdm + h / 2 * k1[1], t + h / 2)
    k3 = _inline(reference, qm + h / 2 * k2[0], qdm + h / 2 * k2[1], t + h / 2)
    k4 = _inline(reference, qm + h * k3[0], qdm + h * k3[1], t + h)
    qm_next = qm + h / 6 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0])
    qdm_next = qdm + h / 6 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1])
    return qm_next, qdm_next


# --- the embedded step: the same equations, laid out for a small work array -------------------

MAX_CHUNK = 8  # rules per call of the parameter-update kernel (straight-line SX code)


@dataclass(frozen=True, eq=False)
class EmbeddedStep:
    """The step as the firmware runs it: `function(z, xbar, t, theta0) -> (tau, seg_0, ..)`.

    Output 0 is tau; output k >= 1 is the slice `segments[k - 1] = (start, length)` of
    z_next, written by the kernel straight into NAME_state.z_next (the segments cover z
    once). `functions`: every CasADi Function the step calls, by name.
    """

    function: ca.Function
    segments: tuple[tuple[int, int], ...]
    functions: dict[str, ca.Function]


def chunk_size(rules: int) -> int:
    """Rules per call of the parameter-update kernel: the largest divisor of N up to
    MAX_CHUNK (N = 625 or 25 -> 5, 81 -> 3), so that the map covers the rules exactly.

    The kernel is straight-line SX code on k rules (about 16 operations each), so the
    compiler keeps a chunk in registers: 5 measured fastest per byte of flash (gcc -O2,
    paper arm: k = 5 11.9 us and +4 kB Cortex-M4 text; k = 25 11.2 us and +20 kB; an MX
    kernel of vector passes on 25 rules 24.9 us)."""
    return max(d for d in range(1, min(rules, MAX_CHUNK) + 1) if rules % d == 0)


def parameter_update(
    v: ca.MX, v0: ca.MX, m: ca.MX, a: ca.MX, b: ca.MX, box: tuple[float, float], ad, ts: float
) -> ca.MX:
    """v + Ts * proj(m a - b (v - v0)): forward Euler of one block of theta.

    This is `build.adaptation_law`'s raw_beta / raw_omega with its scalar gains hoisted
    (a = gate s_i / r, b = gate sigma1 / r; for omega a = gate tau_i s_i / r, m = [mu; 1]),
    then `build.projection` and theta + Ts theta_dot: the same operations in the same order,
    so the same bits (tests/test_export.py checks it against `sampled_step`)."""
    raw = m * a - b * (v - v0)
    return v + ts * projection(v, raw, box[0], box[1], ad.eps_theta)


class _BlockKernels:
    """One switch per parameter box: if the joint adapts (gate 1), the chunked update
    mapped over the rules, else a copy (inside the dead zone the update is exactly theta,
    `dead_zone`), so a joint in its dead zone costs a copy instead of ~15 passes."""

    def __init__(self, rules: int, ad, ts: float):
        self.rules, self.ad, self.ts = rules, ad, ts
        self.k = chunk_size(rules)
        self.functions: dict[str, ca.Function] = {}
        self._switch: dict[tuple[float, float], ca.Function] = {}

    def _make(self, box: tuple[float, float]) -> ca.Function:
        j, k, count = len(self._switch), self.k, self.rules // self.k
        v, v0, m = (ca.SX.sym(name, k) for name in ("v", "v0", "m"))
        a, b = ca.SX.sym("a"), ca.SX.sym("b")
        new = parameter_update(v, v0, m, a, b, box, self.ad, self.ts)
        update = ca.Function(f"theta_update{j}", [v, v0, m, a, b], [new])
        keep = ca.Function(f"theta_keep{j}", [v, v0, m, a, b], [v])
        self.functions.update({update.name(): update, keep.name(): keep})
        if count > 1:  # serial map: a C loop over the chunks, each call on k rules
            update, keep = update.map(count, "serial"), keep.map(count, "serial")
            self.functions.update({update.name(): update, keep.name(): keep})
        switch = ca.Function.if_else(f"theta_block{j}", update, keep)
        self.functions[switch.name()] = switch
        return switch

    def __call__(self, gate, v, v0, m, a, b, box: tuple[float, float]) -> ca.MX:
        """The updated block (k x N/k, column-major = rule order) of v (N entries)."""
        if box not in self._switch:
            self._switch[box] = self._make(box)
        count = self.rules // self.k
        rep = (lambda x: ca.repmat(x, 1, count)) if count > 1 else (lambda x: x)
        v, v0 = as_chunks(v, self.k), as_chunks(v0, self.k)
        return self._switch[box](gate, v, v0, m, rep(a), rep(b))


def as_chunks(x: ca.MX, k: int) -> ca.MX:
    """A column of N entries as a k x N/k matrix (same memory order; free in generated C)."""
    return ca.reshape(x, k, x.numel() // k)


def embedded_step(controller: object, sample_time: float) -> EmbeddedStep:
    """The step of `sampled_step`, formulated for a small work array (docs/export.md).

    Same equations, same floating-point operations in the same order (so the same bits as
    `sampled_step`, checked by the tests), but: the firing strengths are one N-vector held
    as a k x N/k matrix and never copied ([mu; 1] is not formed: ghat_i = omega_i[:N] . mu +
    omega_i[N]); theta advances block by block through a small kernel mapped over chunks of
    k rules, each block written straight into z_next, so no N-vector of the adaptation
    law is live beyond one chunk; a joint inside its dead zone skips its update (a copy).
    """
    from rmfc_codegen import build

    config, n, rules = controller.config, controller.n, controller.rules
    n_th, ad, ts = controller.n_theta, config.adaptation, float(sample_time)
    z = ca.MX.sym("z", state_size(controller))
    xbar = ca.MX.sym("xbar", 2 * n)
    t = ca.MX.sym("t")
    theta0 = ca.MX.sym("theta0", n * n_th)
    qm, qdm = z[:n], z[n : 2 * n]
    theta, vartheta = z[2 * n : 2 * n + n * n_th], z[2 * n + n * n_th :]
    qbar, qdbar = xbar[:n], xbar[n:]
    k = chunk_size(rules)

    def beta(x, i):
        return x[i * n_th : i * n_th + rules]

    def omega(x, i):  # the N rule entries of omega_i; entry N (the always-firing rule) apart
        return x[i * n_th + rules : (i + 1) * n_th - 1]

    def omega_last(x, i):
        return x[(i + 1) * n_th - 1]

    # build.controller_terms, with mu as a k x N/k matrix (a reshape of the Kronecker
    # product, no copy); dot and norm_1 run over the nonzeros in memory order either way.
    mu = [as_chunks(m, k) for m in firing_strengths(xbar, config.labels, controller.rule_base)]
    phis = [phi_term(m) for m in mu]
    phi = ca.vertcat(*phis) if not controller.rule_base.shared else ca.repmat(phis[0], n, 1)
    s = build.sliding_variable(qbar - qm, qdbar - qdm, controller.P)
    varphi = ca.tanh(s * phi / ad.eps)
    ell = build.synthesis_input(qbar, qdbar, t, config.reference)
    fhat = ca.vertcat(*[ca.dot(as_chunks(beta(theta, i), k), mu[i]) for i in range(n)])
    ghat = ca.vertcat(
        *[ca.dot(as_chunks(omega(theta, i), k), mu[i]) + omega_last(theta, i) for i in range(n)]
    )
    tau = build.control_law(ell, fhat, ghat, varphi * vartheta, phi)

    # build.adaptation_law, gains first, then block by block.
    blocks = _BlockKernels(rules, ad, ts)
    outputs = [tau]
    segments: list[tuple[int, int]] = []
    vartheta_next = []
    for i in range(n):
        s_i, tau_i = s[i], tau[i]
        gate = build.dead_zone(s_i, ad.d0[i])
        a_beta, b_beta = gate * s_i / ad.r_beta[i], gate * ad.sigma1 / ad.r_beta[i]
        a_omega = gate * tau_i * s_i / ad.r_omega[i]
        b_omega = gate * ad.sigma1 / ad.r_omega[i]
        beta_box = (-ad.beta_max[i], ad.beta_max[i])
        omega_box = (ad.omega_min[i], ad.omega_max[i])
        start = 2 * n + i * n_th
        outputs.append(
            blocks(gate, beta(theta, i), beta(theta0, i), mu[i], a_beta, b_beta, beta_box)
        )
        outputs.append(
            blocks(gate, omega(theta, i), omega(theta0, i), mu[i], a_omega, b_omega, omega_box)
        )
        outputs.append(
            parameter_update(
                omega_last(theta, i),
                omega_last(theta0, i),
                1.0,
                a_omega,
                b_omega,
                omega_box,
                ad,
                ts,
            )
        )
        segments += [(start, rules), (start + rules, rules), (start + 2 * rules, 1)]
        raw_vartheta = (
            gate * (phi[i] * varphi[i] * s_i - ad.sigma2 * (vartheta[i] - ad.vartheta0[i]))
        ) / ad.r_vartheta[i]
        vartheta_dot = build.projection(
            vartheta[i], raw_vartheta, -ad.vartheta_max[i], ad.vartheta_max[i], ad.eps_theta
        )
        vartheta_next.append(vartheta[i] + ts * vartheta_dot)
    qm_next, qdm_next = rk4_reference(controller.reference, qm, qdm, t, ts)
    outputs += [ca.vertcat(*vartheta_next), qm_next, qdm_next]
    segments += [(2 * n + n * n_th, n), (0, n), (n, n)]
    function = ca.Function("step", [z, xbar, t, theta0], outputs, {"cse": True})
    return EmbeddedStep(function, tuple(segments), blocks.functions)


def initial_z(controller: object, theta0: np.ndarray) -> np.ndarray:
    """z(0) = [qM0; qdM0; theta0; vartheta0] from the configuration (spec Section 2)."""
    config = controller.config
    return np.concatenate(
        [
            np.asarray(config.reference.q0, dtype=float),
            np.asarray(config.reference.qd0, dtype=float),
            np.asarray(theta0, dtype=float).ravel(),
            np.asarray(config.adaptation.vartheta0, dtype=float),
        ]
    )


# --- C tokeniser and CasADi post-processor ----------------------------------------------------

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
            items.append(_make_item([tok], is_pp=True))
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
                items.append(_make_item(current, is_pp=False, is_function=True))
                current, initializer = [], False
        elif tok.text == ";" and depth == 0:
            items.append(_make_item(current, is_pp=False))
            current, initializer = [], False
    if _significant(current):
        raise ExportError("unterminated top-level item at the end of the CasADi source")
    return items


def _make_item(tokens: list[Token], is_pp: bool, is_function: bool = False) -> TopItem:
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


def make_static(text: str) -> str:
    """Give a kept CasADi definition internal linkage, so that two exported packages link
    into one program and `nm` shows only the package's own API."""
    text = text.lstrip()
    return text if text.startswith("static") else "static " + text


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
    items = [_fixed_item(it) for it in items]
    sz_w = int(step.sz_w())
    for k, it in enumerate(items):
        if it.is_function and it.name == kernel:
            text, sz_w = pack_work(step, render(it.tokens))
            items[k] = _make_item(tokenize(text), is_pp=False, is_function=True)
    items = [_uncommented(it) if it.is_function else it for it in items]
    parts = [
        make_static(render(it.tokens).strip() if _is_kernel(it) else _annotate_helper(it))
        for it in reachable_items(items, [kernel])
    ]
    code = "\n\n".join(parts) + "\n"
    left = {t.text for t in tokenize(code) if t.kind == "id"}
    if "casadi_zeros" in left:
        raise ExportError("the kernel still reads casadi_zeros: CasADi's NULL guard changed")
    macros = {it.name for it in items if it.is_pp and it.name}
    missing = sorted((left & macros) - {"casadi_real", "casadi_int"} - _prefix_macros(items))
    if missing:
        raise ExportError(f"the kernel uses CasADi macros {missing}: not supported")
    return code, kernel, sz_w


def _uncommented(item: TopItem) -> TopItem:
    """A function without its comments (and without the lines that held only a comment)."""
    text = render(tok for tok in item.tokens if tok.kind != "comment")
    text = "\n".join(line for line in text.split("\n") if line.strip())
    return _make_item(tokenize(text), is_pp=False, is_function=True)


_SLOT = re.compile(r"\*w(\d+)=w\+(\d+)")  # a vector slot's declaration in a CasADi kernel


def pack_work(step: ca.Function, kernel_text: str) -> tuple[str, int]:
    """(kernel text with its work slots re-placed, reals of `w` the kernel then uses).

    `step.sz_w()` is the virtual machine's figure. The generated C differs in two ways:
    it reads inputs and their slices in place (`wr` pointers), and the VM's slots of those
    slices are later recycled for real vectors, so a kernel's vector slots (declared
    `*wNN=w+OFFSET`) sit in a VM layout with holes and keep apart vectors that are never
    live together in C. Here each slot's live range is read off the kernel itself (the
    statements between the `/* #k */` comments of verbose output are instruction k), its
    size from the instruction list, and the slots are placed first-fit above the scratch
    of called kernels (`w` itself, below the lowest slot), two slots sharing memory only
    if their live ranges do not overlap. Anything unexpected leaves the text as it is and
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
    sizes = _slot_sizes(step)
    if any(index not in sizes for index in slots):
        return kernel_text, sz_w
    extent = min(sz_w, max(offset + sizes[index] for index, offset in slots.items()))
    # The statements between the `/* #k */` comments are instruction k: each must name
    # only slots that instruction k reads or writes (else the layout is not understood).
    pieces = re.split(r"/\* #(\d+): .*? \*/", body[decl_end:])
    touched = _slot_uses(step)
    named: dict[int, set[int]] = {}  # instruction -> the slots its C statements name
    for number, code in zip(pieces[1::2], pieces[2::2], strict=True):
        k = int(number)
        named[k] = {int(x) for x in re.findall(r"\bw(\d+)\b", code)} & set(slots)
        if not named[k] <= touched.get(k, set()):  # (other wNN are scalar locals)
            return kernel_text, extent
    ranges = _live_ranges(step, named)
    for index in set(slots) - set(ranges):  # declared but never named: keep it apart
        ranges[index] = [(0, step.n_instructions())]
    base = min(slots.values())  # the scratch of called kernels lies below
    placed: list[tuple[int, int, list[tuple[int, int]]]] = []  # (offset, size, ranges)
    new_offset: dict[int, int] = {}
    for index in sorted(slots, key=lambda i: (ranges[i][0][0], i)):
        size, mine = sizes[index], ranges[index]
        clashes = [
            (o, sz)
            for o, sz, theirs in placed
            if any(a <= d and c <= b for a, b in mine for c, d in theirs)
        ]
        offset = base
        while any(offset < o + sz and o < offset + size for o, sz in clashes):
            offset = min(o + sz for o, sz in clashes if o + sz > offset)
        placed.append((offset, size, mine))
        new_offset[index] = offset
    need = max(o + sz for o, sz, _ in placed)
    if need >= extent:
        return kernel_text, extent
    text = _SLOT.sub(lambda m: f"*w{m.group(1)}=w+{new_offset[int(m.group(1))]}", kernel_text)
    return text, need


def _slot_uses(step: ca.Function) -> dict[int, set[int]]:
    """Instruction -> the work slots it reads or writes."""
    out: dict[int, set[int]] = {}
    for k in range(step.n_instructions()):
        op = step.instruction_id(k)
        reads = [] if op == ca.OP_INPUT else step.instruction_input(k)
        writes = [] if op == ca.OP_OUTPUT else step.instruction_output(k)
        out[k] = {i for i in (*reads, *writes) if i >= 0}
    return out


def _live_ranges(step: ca.Function, named: dict[int, set[int]]) -> dict[int, list[tuple[int, int]]]:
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


def _slot_sizes(step: ca.Function) -> dict[int, int]:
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


def _is_kernel(item: TopItem) -> bool:
    return item.is_function and re.fullmatch(r"casadi_f\d+", item.name or "") is not None


# CasADi's fmin/fmax helpers call <math.h> fmin/fmax: an out-of-line libm call per element
# at -O2 (about a quarter of the step, measured). The comparison forms inline and differ only
# for NaN operands: fmax(0, NaN) is 0, `0 > NaN ? 0 : NaN` is NaN, so in the projection
# (where CasADi passes the vector operand second) a NaN propagates to z_next and the step's
# finiteness check rejects it instead of committing a masked value.
_HELPER_BODIES = {
    "casadi_fmax": "return x>y ? x : y;",
    "casadi_fmin": "return x<y ? x : y;",
}


def _annotate_helper(item: TopItem) -> str:
    """A CasADi runtime helper's text, its C89-style counter declarations marked for
    cppcheck: it suggests moving `casadi_int i;` into the `if` block that uses it
    (variableScope, a style hint, not a defect); CasADi's own code is kept as written."""
    text = render(item.tokens).strip()
    if not item.is_function:
        return text
    if item.name in _HELPER_BODIES:
        head = text.partition("{")[0]
        if not re.search(r"\(\s*casadi_real x\s*,\s*casadi_real y\s*\)", head):
            raise ExportError(f"unexpected signature of {item.name}: {head.strip()}")
        text = f"{head.rstrip()} {{ {_HELPER_BODIES[item.name]} }}"
    return re.sub(
        r"^(\s*)(casadi_int [\w, ]+;)$",
        r"\1/* cppcheck-suppress variableScope ; CasADi helper, kept as written */\n\1\2",
        text,
        flags=re.MULTILINE,
    )


def _fixed_item(item: TopItem) -> TopItem:
    """`kernel_fixups` applied to a CasADi kernel function (casadi_f0, casadi_f1, ...)."""
    if not _is_kernel(item):
        return item
    fixed = tokenize(kernel_fixups(render(item.tokens).strip()))
    return _make_item(fixed, is_pp=False, is_function=True)


def _prefix_macros(items: Sequence[TopItem]) -> set[str]:
    """Names CasADi maps through CASADI_PREFIX (harmless: the kernel is static)."""
    return {
        it.name for it in items if it.is_pp and it.name and "CASADI_PREFIX(" in it.tokens[0].text
    }


# --- package data and text ---------------------------------------------------------------


@dataclass(frozen=True)
class PackageData:
    """Everything the templates need, computed once."""

    options: ExportOptions
    n: int
    rules: int
    n_theta: int
    n_z: int
    sz_arg: int
    sz_res: int
    sz_iw: int
    sz_w: int
    kernel_code: str
    kernel_name: str
    segments: tuple[tuple[int, int], ...]  # z_next slice of each kernel output after tau
    theta0: tuple[float, ...]
    vartheta0: tuple[float, ...]
    q0: tuple[float, ...]
    qd0: tuple[float, ...]
    digest: str
    command: str

    @property
    def real(self) -> str:
        return self.options.precision


def is_paper_arm(arm: object) -> bool:
    """True for the paper's two-link arm (Table I, real or nominal parameters)."""
    from derive import arm_to_mapping, paper_arm

    mine = arm_to_mapping(arm)
    return any(mine == arm_to_mapping(paper_arm(nominal=nom)) for nom in (False, True))


def config_for(arm: object, options: ExportOptions) -> RMFCConfig:
    """The controller configuration of the export: the paper's numbers for the paper's arm
    (with the chosen rule base), else the defaults `rmfc_codegen.arms` derives from the
    arm's own joint ranges and model (reference model, labels, open parameters)."""
    from rmfc_codegen.cli import UserError

    if is_paper_arm(arm):
        return paper_config(rule_base=options.rule_base)
    from derive import derive_dynamics
    from rmfc_codegen.arms import ArmSetupError, arm_config, joint_ranges

    limits = tuple(getattr(link, "range", None) for link in arm.links)
    try:
        ranges = joint_ranges(arm.joint_types, limits if any(limits) else None)
        config, _, _ = arm_config(derive_dynamics(arm), ranges, rule_base=options.rule_base)
    except (ArmSetupError, ValueError) as exc:
        raise UserError(f"arm: no controller configuration: {exc}") from None
    return config


def options_digest(arm: object, config: RMFCConfig, options: ExportOptions) -> str:
    """sha256 of the arm, the configuration and the options (canonical JSON)."""
    from derive import arm_to_mapping

    data = {"arm": arm_to_mapping(arm), "config": asdict(config), "options": asdict(options)}
    text = json.dumps(data, sort_keys=True, separators=(",", ":"), default=repr)
    return hashlib.sha256(text.encode()).hexdigest()


def export_command(arm_name: str, options: ExportOptions) -> str:
    """The command line that regenerates the package (the arm's file name, no host path)."""
    return (
        f"rmfc export-c {arm_name} --out DIR --precision {options.precision} "
        f"--sample-time {options.sample_time!r} --prefix {options.prefix} "
        f"--rule-base {options.rule_base} --seed {options.seed} --theta0 {options.theta0}"
    )


def package_data(arm: object, arm_name: str, options: ExportOptions) -> PackageData:
    """Build the controller, its sampled step and the reduced CasADi kernel."""
    from rmfc_codegen.build import build_controller

    validate_options(options)
    config = config_for(arm, options)
    controller = build_controller(config)
    theta0 = make_theta0(arm, config, options)
    embedded = embedded_step(controller, float(options.sample_time))
    step = embedded.function
    code, kernel, sz_w = casadi_kernel(step)
    if options.precision == "float":
        code = to_single_precision(code)
    return PackageData(
        options=options,
        n=controller.n,
        rules=controller.rules,
        n_theta=controller.n * controller.n_theta,
        n_z=state_size(controller),
        sz_arg=int(step.sz_arg()),
        sz_res=int(step.sz_res()),
        sz_iw=int(step.sz_iw()),
        sz_w=sz_w,
        kernel_code=code,
        kernel_name=kernel,
        segments=embedded.segments,
        theta0=tuple(float(v) for v in theta0),
        vartheta0=tuple(float(v) for v in config.adaptation.vartheta0),
        q0=tuple(float(v) for v in config.reference.q0),
        qd0=tuple(float(v) for v in config.reference.qd0),
        digest=options_digest(arm, config, options),
        command=export_command(arm_name, options),
    )


def make_theta0(arm: object, config: RMFCConfig, options: ExportOptions) -> np.ndarray:
    """theta0 of the package: random from the seed, or the nominal-model least squares
    (initialise.nominal_theta0) with the arm file's own dynamics as the nominal model."""
    from rmfc_codegen.initialise import nominal_theta0, random_theta0

    if options.theta0 == "random":
        return random_theta0(config, options.seed)
    from derive import derive_dynamics

    theta0, _ = nominal_theta0(config, derive_dynamics(arm), seed=options.seed)
    return np.asarray(theta0, dtype=float)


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


def state_bytes(d: PackageData) -> int:
    """sizeof(NAME_state) on a 32-bit target (reals, int work, one pointer)."""
    size = 4 if d.real == "float" else 8
    return size * (2 * d.n_z + d.sz_w) + 4 * d.sz_iw + 4


def render_header(d: PackageData) -> str:
    """NAME.h: sizes, status codes, types and the two functions."""
    p, up = d.options.prefix, d.options.prefix.upper()
    status = "\n".join(
        f"#define {up}_{name} {code} /* {text.replace('NAME_', p + '_')} */"
        for name, code, text in STATUS_CODES
    )
    iw_field = (
        f"    int iw[{up}_SZ_IW];               /* CasADi integer work */\n" if d.sz_iw else ""
    )
    return f"""/* {p}.h: robust fuzzy model-following controller (RMFC), exported as C99.
 *
 * Generated by rmfc-codegen {rmfc_codegen.__version__} with CasADi {ca.__version__}; do not edit.
 * Regenerate with: {d.command}
 * sha256 of the arm and the options: {d.digest}
 * Arithmetic and API in {d.real} (type {p}_real; see README.md).
 */
#ifndef {up}_H
#define {up}_H

#define {up}_RMFC_CODEGEN_VERSION "{rmfc_codegen.__version__}"
#define {up}_CASADI_VERSION "{ca.__version__}"
#define {up}_CONFIG_SHA256 "{d.digest}"

#define {up}_N {d.n} /* joints */
#define {up}_RULES {d.rules} /* fuzzy rules per joint, N */
#define {up}_N_THETA {d.n_theta} /* adaptive parameters theta, n (2N + 1) */
#define {up}_N_Z {d.n_z} /* controller state z = [qM; qdM; theta; vartheta] */
#define {up}_SAMPLE_TIME {d.options.sample_time!r} /* s: the period one step advances */
#define {up}_SZ_ARG {d.sz_arg} /* CasADi argument pointers (on the stack) */
#define {up}_SZ_RES {d.sz_res} /* CasADi result pointers (on the stack) */
#define {up}_SZ_IW {d.sz_iw} /* CasADi integer work (in the state) */
#define {up}_SZ_W {d.sz_w} /* CasADi real work (in the state), slots packed by rmfc-codegen */

/* Status codes of {p}_init and {p}_step. On any error of {p}_step, tau_out holds
 * zeros (the safe torque) and the controller state z is exactly as before the call. */
{status}

typedef {d.real} {p}_real;

/* Initial values, and theta0: the initial adaptive parameters and the target of the
 * sigma-modification, read on every step (the array must outlive the state using it). */
typedef struct {{
    const {p}_real *theta0;            /* {up}_N_THETA entries, joint-major */
    {p}_real vartheta_init[{up}_N];    /* vartheta(0) */
    {p}_real qM_init[{up}_N];          /* reference model position at t0 */
    {p}_real qdM_init[{up}_N];         /* reference model velocity at t0 */
}} {p}_params;

/* One controller. z and theta0 are its state; the rest is scratch whose contents are
 * meaningless between calls. About {state_bytes(d)} bytes: give it static storage. */
typedef struct {{
    {p}_real z[{up}_N_Z];              /* qM, qdM, theta (joint-major), vartheta */
    const {p}_real *theta0;            /* from the params given to {p}_init */
    {p}_real z_next[{up}_N_Z];         /* scratch: a step is committed only if finite */
    {p}_real w[{up}_SZ_W];             /* CasADi real work */
{iw_field}}} {p}_state;

/* theta0 embedded at export time (in flash; {d.options.theta0_text}),
 * the configured vartheta0 and the reference model's initial state. */
extern const {p}_params {p}_default_params;

/* z = [qM_init; qdM_init; theta0; vartheta_init] (params NULL: {p}_default_params).
 * Returns {up}_OK, {up}_ERR_ARGUMENT (a NULL pointer) or {up}_ERR_INPUT (a non-finite
 * initial value; the state is then untouched). */
int {p}_init({p}_state *state, const {p}_params *params);

/* One sample period starting at time t (s; t = t0 + k {up}_SAMPLE_TIME): tau_out
 * ({up}_N entries) = the torque to hold over [t, t + Ts) given the measurement qbar,
 * qdbar ({up}_N each); then the reference model (RK4) and the adaptive parameters
 * (forward Euler) advance to t + Ts. Returns a status code above. */
int {p}_step({p}_state *state, const {p}_real qbar[], const {p}_real qdbar[], {p}_real t,
    {p}_real tau_out[]);

#endif /* {up}_H */
"""


def render_source(d: PackageData) -> str:
    """NAME.c: the reduced CasADi kernel, theta0, and init/step around them."""
    p, up, prec = d.options.prefix, d.options.prefix.upper(), d.real
    iw_arg = "state->iw" if d.sz_iw else "0"
    iw_clear = (
        f"    for (i = 0; i < {up}_SZ_IW; ++i) {{\n        state->iw[i] = 0;\n    }}\n"
        if d.sz_iw
        else ""
    )
    single = "; single precision" if prec == "float" else ""
    res_lines = "".join(
        f"    res[{k + 1}] = state->z_next + {start}; /* {length} entries */\n"
        for k, (start, length) in enumerate(d.segments)
    )
    return f"""/* {p}.c: the RMFC step, generated by rmfc-codegen {rmfc_codegen.__version__} with \
CasADi {ca.__version__}.
 * Do not edit: regenerate with {d.command}
 * Only <math.h> is used (isfinite and the {prec} math functions); no malloc, no mutable
 * static data: everything a step writes lives in the caller's {p}_state. */
#include <math.h>

#include "{p}.h"

/* The CasADi kernel below reads these type names. */
typedef {p}_real casadi_real;
typedef int casadi_int;

/* ---- CasADi {ca.__version__} code of step(z, xbar, t, theta0) -> (tau, z_next in slices), reduced
 * to the kernel and the helpers it calls{single} ---- */

{d.kernel_code}
/* ---- end of CasADi code ---- */

static const {p}_real {p}_theta0_data[{up}_N_THETA] = {{
{c_array(d.theta0, prec)}
}};

const {p}_params {p}_default_params = {{
    {p}_theta0_data, /* {d.options.theta0_text} */
    {{{", ".join(c_literal(v, prec) for v in d.vartheta0)}}},
    {{{", ".join(c_literal(v, prec) for v in d.q0)}}},
    {{{", ".join(c_literal(v, prec) for v in d.qd0)}}}
}};

static int {p}_all_finite(const {p}_real *x, int count)
{{
    int i;
    for (i = 0; i < count; ++i) {{
        if (!isfinite(x[i])) {{
            return 0;
        }}
    }}
    return 1;
}}

int {p}_init({p}_state *state, const {p}_params *params)
{{
    int i;
    if (state == 0) {{
        return {up}_ERR_ARGUMENT;
    }}
    if (params == 0) {{
        params = &{p}_default_params;
    }}
    if (params->theta0 == 0) {{
        return {up}_ERR_ARGUMENT;
    }}
    if (!{p}_all_finite(params->theta0, {up}_N_THETA)
        || !{p}_all_finite(params->vartheta_init, {up}_N)
        || !{p}_all_finite(params->qM_init, {up}_N)
        || !{p}_all_finite(params->qdM_init, {up}_N)) {{
        return {up}_ERR_INPUT;
    }}
    for (i = 0; i < {up}_N; ++i) {{
        state->z[i] = params->qM_init[i];
        state->z[{up}_N + i] = params->qdM_init[i];
        state->z[2 * {up}_N + {up}_N_THETA + i] = params->vartheta_init[i];
    }}
    for (i = 0; i < {up}_N_THETA; ++i) {{
        state->z[2 * {up}_N + i] = params->theta0[i];
    }}
    for (i = 0; i < {up}_N_Z; ++i) {{
        state->z_next[i] = 0;
    }}
    for (i = 0; i < {up}_SZ_W; ++i) {{
        state->w[i] = 0;
    }}
{iw_clear}    state->theta0 = params->theta0;
    return {up}_OK;
}}

int {p}_step({p}_state *state, const {p}_real qbar[], const {p}_real qdbar[], {p}_real t,
    {p}_real tau_out[])
{{
    const casadi_real *arg[{up}_SZ_ARG];
    casadi_real *res[{up}_SZ_RES];
    {p}_real xbar[2 * {up}_N];
    {p}_real tau[{up}_N];
    int i;
    if (tau_out == 0) {{
        return {up}_ERR_ARGUMENT;
    }}
    for (i = 0; i < {up}_N; ++i) {{
        tau_out[i] = 0; /* the safe torque, until the step succeeds */
    }}
    if (state == 0 || qbar == 0 || qdbar == 0 || state->theta0 == 0) {{
        return {up}_ERR_ARGUMENT;
    }}
    /* Reject a bad sample before anything is written to the state. */
    for (i = 0; i < {up}_N; ++i) {{
        xbar[i] = qbar[i];
        xbar[{up}_N + i] = qdbar[i];
    }}
    if (!{p}_all_finite(xbar, 2 * {up}_N) || !{p}_all_finite(&t, 1)) {{
        return {up}_ERR_INPUT;
    }}
    arg[0] = state->z;
    arg[1] = xbar;
    arg[2] = &t;
    arg[3] = state->theta0;
    res[0] = tau;
{res_lines}    if ({d.kernel_name}(arg, res, {iw_arg}, state->w, 0) != 0) {{
        return {up}_ERR_NONFINITE;
    }}
    /* Commit only a finite result, so that a bad sample never corrupts the controller. */
    if (!{p}_all_finite(tau, {up}_N) || !{p}_all_finite(state->z_next, {up}_N_Z)) {{
        return {up}_ERR_NONFINITE;
    }}
    for (i = 0; i < {up}_N_Z; ++i) {{
        state->z[i] = state->z_next[i];
    }}
    for (i = 0; i < {up}_N; ++i) {{
        tau_out[i] = tau[i];
    }}
    return {up}_OK;
}}
"""


EXAMPLE_STEPS = 200  # samples of the example's fixed input sequence


def render_example(d: PackageData) -> str:
    """example_main.c: a fixed input sequence, one printed line of torques per sample."""
    p, up = d.options.prefix, d.options.prefix.upper()
    return f"""/* example_main.c: drive {p} with a fixed, deterministic input sequence and print the
 * torques, one line per sample: k status tau_1 .. tau_n. The rmfc-codegen tests run it on
 * the host and as an ARM build under qemu and compare the output. */
#include <math.h>
#include <stdio.h>

#include "{p}.h"

#define STEPS {EXAMPLE_STEPS}

/* Static storage: the state holds the work arrays and is too big for a small stack. */
static {p}_state controller;

int main(void)
{{
    {p}_real qbar[{up}_N], qdbar[{up}_N], tau[{up}_N];
    int k, i;
    if ({p}_init(&controller, 0) != {up}_OK) {{
        return 1;
    }}
    for (k = 0; k < STEPS; ++k) {{
        const double t = k * {up}_SAMPLE_TIME;
        int status;
        for (i = 0; i < {up}_N; ++i) {{
            /* a smooth made-up measurement around the reference's start */
            const double q0 = (double){p}_default_params.qM_init[i];
            qbar[i] = ({p}_real)(q0 + 0.3 * sin(2.0 * t + i));
            qdbar[i] = ({p}_real)(0.6 * cos(2.0 * t + i));
        }}
        status = {p}_step(&controller, qbar, qdbar, ({p}_real)t, tau);
        printf("%d %d", k, status);
        for (i = 0; i < {up}_N; ++i) {{
            printf(" %.17g", (double)tau[i]);
        }}
        printf("\\n");
    }}
    return 0;
}}
"""


def render_makefile(d: PackageData) -> str:
    """Makefile: lib NAME.a and the example; CC/CFLAGS overridable for cross builds."""
    p = d.options.prefix
    return f"""# Makefile of the exported RMFC package {p} (generated by rmfc-codegen).
#   make                 -> lib{p}.a and ./example (host)
#   make lib{p}.a CC=arm-none-eabi-gcc \\
#     CFLAGS='-std=c99 -O2 -mcpu=cortex-m4 -mthumb -mfloat-abi=hard -mfpu=fpv4-sp-d16'
CC ?= cc
AR ?= ar
CFLAGS ?= -std=c99 -O2 -Wall -Wextra -pedantic
LDLIBS = -lm

all: lib{p}.a example

{p}.o: {p}.c {p}.h
\t$(CC) $(CFLAGS) -c {p}.c -o $@

example_main.o: example_main.c {p}.h
\t$(CC) $(CFLAGS) -c example_main.c -o $@

lib{p}.a: {p}.o
\t$(AR) rcs $@ {p}.o

example: example_main.o {p}.o
\t$(CC) $(LDFLAGS) -o $@ example_main.o {p}.o $(LDLIBS)

clean:
\trm -f {p}.o example_main.o lib{p}.a example

.PHONY: all clean
"""


def render_cmake(d: PackageData) -> str:
    """CMakeLists.txt: a static library target and the example."""
    p = d.options.prefix
    return f"""# CMake build of the exported RMFC package {p} (generated by rmfc-codegen).
cmake_minimum_required(VERSION 3.10)
project({p} C)

add_library({p} STATIC {p}.c)
set_target_properties({p} PROPERTIES C_STANDARD 99 C_STANDARD_REQUIRED ON)
target_include_directories({p} PUBLIC ${{CMAKE_CURRENT_SOURCE_DIR}})
find_library(MATH_LIBRARY m)
if(MATH_LIBRARY)
  target_link_libraries({p} PUBLIC ${{MATH_LIBRARY}})
endif()

add_executable({p}_example example_main.c)
target_link_libraries({p}_example PRIVATE {p})
"""


def render_readme(d: PackageData) -> str:
    """README.md of the package: API, scheme, status codes, precision, sizes."""
    p, up, prec = d.options.prefix, d.options.prefix.upper(), d.real
    size = 4 if prec == "float" else 8
    status = "\n".join(
        f"| `{up}_{name}` | {code} | {text.replace('NAME_', p + '_')} |"
        for name, code, text in STATUS_CODES
    )
    float_note = (
        " The time t is a float too, so the reference signal v(t) loses resolution as t "
        "grows (one ulp is 2e-6 s at t = 20 s, 1e-3 s at t = 1e4 s): restart t where the "
        "reference allows it."
        if prec == "float"
        else ""
    )
    return f"""# {p}: the RMFC as an embedded C99 package

Robust fuzzy model-following controller (Tsai, Wang, Lin) for a {d.n}-joint arm, rule base
"{d.options.rule_base}" ({d.rules} rules per joint), exported by rmfc-codegen
{rmfc_codegen.__version__} with CasADi {ca.__version__}. Do not edit; regenerate with

    {d.command}

sha256 of the arm and the options: `{d.digest}` (`{up}_CONFIG_SHA256`).

## Files
- `{p}.h`, `{p}.c`: the controller. C99, only `<math.h>` (`isfinite` and the {prec} math
  functions); no malloc and no mutable static data: each `{p}_state` is one independent
  controller, so several run in one program.
- `example_main.c`: runs a fixed input sequence and prints the torques (uses `<stdio.h>`).
- `Makefile` (`make` builds `lib{p}.a` and `example`), `CMakeLists.txt`.

## API
```c
static {p}_state s;                     /* about {state_bytes(d)} bytes: static storage */
{p}_init(&s, 0);                        /* 0: {p}_default_params, theta0 embedded */
status = {p}_step(&s, qbar, qdbar, t, tau);  /* once per sample period */
```
- `{p}_init(state, params)`: z = [qM_init; qdM_init; theta0; vartheta_init]. The state keeps
  the pointer `params->theta0` ({size * d.n_theta} bytes): theta0 is also the target of the
  sigma-modification, read every step, so a custom theta0 array must outlive the state.
- `{p}_step(state, qbar, qdbar, t, tau_out)`: call at t = t0 + k Ts, Ts =
  `{up}_SAMPLE_TIME` = {d.options.sample_time!r} s; `tau_out` is the torque to hold over
  [t, t + Ts). Every array has `{up}_N` = {d.n} entries.
- Precision: everything is {prec}, the API included (`{p}_real`: literals, work arrays,
  math functions; a Cortex-M4 build of the float package needs no double at all).{float_note}

## Status codes and the safe torque
On any error `tau_out` holds zeros, the safe torque (hand the arm to its brakes or a
fallback), and the controller state `z` is exactly as before the call: the step is computed
into the scratch `z_next` and committed only if tau and every entry of z_next are finite. A
non-finite input is rejected before anything is written, so then the whole `{p}_state` is
byte-identical.

| code | value | meaning |
|---|---|---|
{status}

## What one step computes (period Ts, measurement and torque held)
1. tau = (ell - fhat - varphi vartheta phi) / ghat (paper eq. 15) from the firing strengths
   of xbar = [qbar; qdbar] and the start-of-period state.
2. The reference model qddM = L1 qM + L2 qdM + v(t) advances by one classical RK4 step.
3. theta and vartheta advance by one forward-Euler step of the adaptation law (eqs. 24-28:
   dead zone, sigma-modification toward theta0, projection onto the box), evaluated with the
   same firing strengths, s and tau as the torque.

## Building
C99 and `-lm`, no other dependency. `make` uses `-O2`; `-O3 -march=native` on a host
gains about a quarter on x86-64 (benchmarks/export_step.py of rmfc-codegen).
Copy loops may become `memcpy`/`memset` calls under GCC (which requires them even when
freestanding); `-fno-tree-loop-distribute-patterns` avoids that.

## Sizes
State z: {d.n_z} reals, and as many for the scratch z_next; CasADi work: {d.sz_w} reals and
{d.sz_iw} ints (inside the state: the firing strengths, one block of parameters and a few
short vectors, slots shared by live range); theta0: {d.n_theta} reals (flash); stack:
{d.sz_arg + d.sz_res} pointers and {3 * d.n} reals.
"""


def render_package(d: PackageData) -> dict[str, str]:
    """File name -> contents of the whole package."""
    p = d.options.prefix
    return {
        f"{p}.h": render_header(d),
        f"{p}.c": render_source(d),
        "example_main.c": render_example(d),
        "Makefile": render_makefile(d),
        "CMakeLists.txt": render_cmake(d),
        "README.md": render_readme(d),
    }


def export_package(arm: object, arm_name: str, options: ExportOptions) -> dict[str, str]:
    """The exported package of `arm` as file name -> text (deterministic bytes)."""
    return render_package(package_data(arm, arm_name, options))


def write_package(files: dict[str, str], out: Path) -> list[Path]:
    """Write the files into `out` (created); return their paths."""
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for name, text in sorted(files.items()):
        path = out / name
        path.write_bytes(text.encode("utf-8"))
        paths.append(path)
    return paths


# --- the committed packages (golden files) -----------------------------------------------

# generated/ of a source checkout (this file's repository); an installed copy has none, so
# the tests and --update-generated name the folder (default: ./generated).
_SOURCE_GENERATED = Path(__file__).resolve().parent.parent / "generated"
GENERATED_DIR = _SOURCE_GENERATED if _SOURCE_GENERATED.is_dir() else Path("generated")
PAPER_ARM_NAME = "paper_2link.toml"


def paper_packages() -> dict[str, ExportOptions]:
    """Folder under generated/ -> options of the committed paper-arm packages."""
    return {
        "rmfc_paper_double": ExportOptions(prefix="rmfc_paper", precision="double"),
        "rmfc_paper_float": ExportOptions(prefix="rmfc_paper", precision="float"),
    }


def generated_files() -> dict[str, dict[str, str]]:
    """Folder -> file -> text of every committed package, regenerated now."""
    from derive import paper_arm

    arm = paper_arm()
    return {
        folder: export_package(arm, PAPER_ARM_NAME, opts)
        for folder, opts in paper_packages().items()
    }


def update_generated(root: Path = GENERATED_DIR) -> list[Path]:
    """Rewrite generated/ from the current code; return the written files."""
    written = []
    for folder, files in generated_files().items():
        target = root / folder
        if target.exists():
            for stale in target.iterdir():
                if stale.is_file() and stale.name not in files:
                    stale.unlink()
        written += write_package(files, target)
    return written


# --- command line ----------------------------------------------------------------------


def add_commands(sub: argparse._SubParsersAction) -> None:
    """`rmfc export-c ARM.toml --out DIR [...]` (the export block of rmfc_codegen.cli)."""
    p = sub.add_parser(
        "export-c",
        help="write the RMFC of an arm as an embedded C99 package",
        description=__doc__.split("\n\n")[0],
    )
    p.add_argument("arm", help="arm file (.toml or .urdf) or the name of a shipped arm")
    p.add_argument("--out", required=True, help="output directory (created)")
    p.add_argument("--precision", choices=PRECISIONS, default="double")
    p.add_argument(
        "--sample-time", type=float, default=DEFAULT_SAMPLE_TIME, help="sample period Ts in s"
    )
    p.add_argument("--prefix", default=DEFAULT_PREFIX, help="C name prefix and file name")
    p.add_argument("--rule-base", choices=RULE_BASES, default="grid")
    p.add_argument("--seed", type=int, default=DEFAULT_SEED, help="seed of the random theta0")
    p.add_argument(
        "--theta0",
        choices=THETA0_SOURCES,
        default="random",
        help="random (paper Section V) or fitted to the arm file's model (Remark 4)",
    )
    p.set_defaults(func=cmd_export_c)


def cmd_export_c(args: argparse.Namespace) -> int:
    """Load the arm, export, write the files, print what was written."""
    from derive import ArmError, arm_path, load_any
    from rmfc_codegen.cli import UserError

    options = validate_options(
        ExportOptions(
            prefix=args.prefix,
            precision=args.precision,
            sample_time=args.sample_time,
            rule_base=args.rule_base,
            seed=args.seed,
            theta0=args.theta0,
        )
    )
    path = arm_path(args.arm)
    if not path.is_file():
        raise UserError(f"arm: no such file or shipped arm {args.arm!r}")
    try:
        arm = load_any(path)
    except ArmError as exc:
        raise UserError(str(exc)) from None
    files = export_package(arm, path.name, options)
    for written in write_package(files, Path(args.out)):
        print(written)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """`python -m rmfc_codegen.export --update-generated`."""
    parser = argparse.ArgumentParser(prog="python -m rmfc_codegen.export")
    parser.add_argument(
        "--update-generated", action="store_true", help="rewrite generated/ (golden files)"
    )
    parser.add_argument(
        "--root", type=Path, default=GENERATED_DIR, help=f"folder (default {GENERATED_DIR})"
    )
    args = parser.parse_args(argv)
    if not args.update_generated:
        parser.print_help()
        return 0
    for path in update_generated(args.root):
        print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
