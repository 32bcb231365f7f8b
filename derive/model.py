"""The derived model as plain data, and its translations.

A `Model` is a JSON-serialisable straight-line program (what the cache stores):
``assign`` is a list of ``[name, node]`` in evaluation order, and ``H``, ``Cqd``, ``g``
(and ``C`` when derived) are nodes (nested lists). A node is a number, a variable name
(``q0``, ``qd1``, or a bound name), or ``[op, *args]`` with op one of ``+ * ^ sin cos``.
The translators below read this one format: SymPy -> Model, Model -> CasADi SX, Model ->
Python/NumPy source, Model -> SymPy (for LaTeX). Keeping them over one tiny grammar makes
each a few lines, and anything outside the grammar is an internal error here, never a
SymPy/CasADi traceback from deep inside a user call.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import casadi as ca
import sympy as sp

from .derivation import Derivation

Node = Any  # float | int | str | list


def _to_node(expr: sp.Expr) -> Node:
    if expr.is_Integer:
        return int(expr)
    if expr.is_Number:  # Float or Rational: parameters are doubles anyway
        return float(expr)
    if expr.is_Symbol:
        return expr.name
    if expr.is_Add:
        return ["+", *(_to_node(a) for a in expr.args)]
    if expr.is_Mul:
        return ["*", *(_to_node(a) for a in expr.args)]
    if expr.is_Pow:
        return ["^", _to_node(expr.base), _to_node(expr.exp)]
    if isinstance(expr, sp.sin):
        return ["sin", _to_node(expr.args[0])]
    if isinstance(expr, sp.cos):
        return ["cos", _to_node(expr.args[0])]
    raise AssertionError(f"derive: unexpected expression {type(expr).__name__}")


def model_from_derivation(d: Derivation) -> dict:
    """The JSON form of a derivation."""
    model = {
        "n": d.n,
        "assign": [[s.name, _to_node(e)] for s, e in d.assignments],
        "H": [[_to_node(e) for e in row] for row in d.H],
        "Cqd": [_to_node(e) for e in d.Cqd],
        "g": [_to_node(e) for e in d.g],
    }
    if d.C is not None:
        model["C"] = [[_to_node(e) for e in row] for row in d.C]
    return model


# ----------------------------------------------------------------------------------------
def _names(node: Node, out: set[str]) -> None:
    if isinstance(node, str):
        out.add(node)
    elif isinstance(node, list):
        for a in node[1:]:
            _names(a, out)


def needed_assignments(model: dict, roots: list[Node]) -> list[list]:
    """The bindings that ``roots`` depend on, in evaluation order."""
    bound = {name: i for i, (name, _) in enumerate(model["assign"])}
    keep: set[int] = set()
    names: set[str] = set()
    for r in roots:
        _names(r, names)
    stack = [bound[x] for x in names if x in bound]
    while stack:
        i = stack.pop()
        if i in keep:
            continue
        keep.add(i)
        sub: set[str] = set()
        _names(model["assign"][i][1], sub)
        stack.extend(bound[x] for x in sub if x in bound)
    return [model["assign"][i] for i in sorted(keep)]


def count_operations(model: dict) -> int:
    """Arithmetic operations of the whole program (n-ary + and * count n-1; sin, cos, ^ one)."""
    def ops(node: Node) -> int:
        if not isinstance(node, list):
            return 0
        here = len(node) - 2 if node[0] in ("+", "*") else 1
        return here + sum(ops(a) for a in node[1:])

    total = sum(ops(e) for _, e in model["assign"])
    for key in ("H", "C"):
        total += sum(ops(e) for row in model.get(key, ()) for e in row)
    return total + sum(ops(e) for e in model["Cqd"]) + sum(ops(e) for e in model["g"])


def _evaluate(node: Node, env: dict[str, Any], number: Callable, ops: dict) -> Any:
    if isinstance(node, str):
        return env[node]
    if not isinstance(node, list):
        return number(node)
    args = [_evaluate(a, env, number, ops) for a in node[1:]]
    return ops[node[0]](args)


def _product(args: list) -> Any:
    out = args[0]
    for a in args[1:]:
        out = out * a
    return out


def _sum(args: list) -> Any:
    out = args[0]
    for a in args[1:]:
        out = out + a
    return out


def _power(base: Any, exp: Any, symbolic: bool) -> Any:
    if isinstance(exp, float | int) and float(exp).is_integer() and exp >= 0:
        e = int(exp)
        if e == 2:
            return base * base
    return base**exp


_CASADI_OPS = {"+": _sum, "*": _product, "^": lambda a: _power(a[0], a[1], True),
               "sin": lambda a: ca.sin(a[0]), "cos": lambda a: ca.cos(a[0])}


def to_casadi(model: dict, q: ca.SX, qd: ca.SX) -> dict[str, ca.SX]:
    """SX expressions of H, Cqd, g (and C if the model has it) in the symbols q, qd."""
    n = model["n"]
    env: dict[str, Any] = {f"q{j}": q[j] for j in range(n)}
    env.update({f"qd{j}": qd[j] for j in range(n)})
    for name, node in model["assign"]:
        env[name] = _evaluate(node, env, float, _CASADI_OPS)

    def ev(node: Node) -> Any:
        return _evaluate(node, env, float, _CASADI_OPS)

    def matrix(rows: list) -> ca.SX:
        return ca.vertcat(*[ca.horzcat(*[ev(e) for e in row]) for row in rows])

    out = {"H": matrix(model["H"]), "Cqd": ca.vertcat(*[ev(e) for e in model["Cqd"]]),
           "g": ca.vertcat(*[ev(e) for e in model["g"]])}
    if "C" in model:
        out["C"] = matrix(model["C"])
    return out


def ldl_solve(A: ca.SX, b: ca.SX) -> ca.SX:
    """Solve A x = b for symmetric positive definite A by an LDL^T factorisation
    (Golub & Van Loan, alg. 4.1.2): a linear solve, no inverse, no square roots."""
    n = A.shape[0]
    L = [[None] * n for _ in range(n)]
    D = [None] * n
    for j in range(n):
        D[j] = A[j, j] - sum((L[j][k] * L[j][k] * D[k] for k in range(j)), ca.SX(0))
        for i in range(j + 1, n):
            L[i][j] = (A[i, j] - sum((L[i][k] * L[j][k] * D[k] for k in range(j)),
                                     ca.SX(0))) / D[j]
    y = [None] * n
    for i in range(n):  # L y = b
        y[i] = b[i] - sum((L[i][k] * y[k] for k in range(i)), ca.SX(0))
    x = [None] * n
    for i in reversed(range(n)):  # D L^T x = y
        x[i] = y[i] / D[i] - sum((L[k][i] * x[k] for k in range(i + 1, n)), ca.SX(0))
    return ca.vertcat(*x)


# ----------------------------------------------------------------------------------------
def _py(node: Node) -> tuple[str, int]:
    """Python source of a node and its binding strength: 0 sum, 1 negated term,
    2 product, 3 power, 4 atom or call. A child is parenthesised when it binds weaker
    than its context needs, so the text evaluates exactly as the tree."""
    if isinstance(node, str):
        return node, 4
    if not isinstance(node, list):
        text = repr(float(node)) if isinstance(node, float) else str(node)
        return text, (1 if text.startswith("-") else 4)
    op, args = node[0], [_py(a) for a in node[1:]]

    def wrap(arg: tuple[str, int], need: int) -> str:
        return arg[0] if arg[1] >= need else f"({arg[0]})"

    if op in ("sin", "cos"):
        return f"{op}({args[0][0]})", 4
    if op == "^":
        return f"{wrap(args[0], 4)}**{wrap(args[1], 4)}", 3
    if op == "*":
        if args[0][0] in ("-1", "-1.0") and len(args) > 1:
            return "-" + "*".join(wrap(a, 2) for a in args[1:]), 1
        return "*".join(wrap(a, 2) for a in args), 2
    if op == "+":
        text = wrap(args[0], 1)
        for a in args[1:]:
            if a[1] == 1:  # "-rest" where rest binds at least as tightly as a product
                text += f" - {a[0][1:]}"
            else:
                text += f" + {wrap(a, 1)}"
        return text, 0
    raise AssertionError(op)


def _py_expr(node: Node) -> str:
    return _py(node)[0]


def _py_function(model: dict, name: str, args: str, roots: list[Node], shape: str,
                 doc: str) -> list[str]:
    n = model["n"]
    lines = [f"def {name}({args}):", f'    """{doc}"""']
    q_names = ", ".join(f"q{j}" for j in range(n))
    lines.append(f"    {q_names}, = (float(v) for v in q)")
    if "qd" in args:
        qd_names = ", ".join(f"qd{j}" for j in range(n))
        lines.append(f"    {qd_names}, = (float(v) for v in qd)")
    for var, node in needed_assignments(model, roots):
        lines.append(f"    {var} = {_py_expr(node)}")
    if shape == "matrix":
        rows = [roots[i * n:(i + 1) * n] for i in range(n)]
        body = ", ".join("[" + ", ".join(_py_expr(e) for e in row) + "]" for row in rows)
    else:
        body = ", ".join(_py_expr(e) for e in roots)
    lines.append(f"    return np.array([{body}], dtype=float)")
    return lines + ["", ""]


def to_python_source(model: dict, title: str) -> str:
    """A standalone Python module (math + NumPy) with mass_matrix, coriolis_matrix (if the
    model has C), coriolis, gravity and forward_dynamics; `Dynamics`' NumPy path runs it."""
    flat = lambda rows: [e for row in rows for e in row]  # noqa: E731
    out = [f'"""{title}: H(q) qdd + C(q, qd) qd + g(q) = tau.', "",
           "Generated by rmfc-codegen `derive` (do not edit). Joints are 0-based: q0, q1, ...",
           '"""', "", "from math import cos, sin", "", "import numpy as np", "", ""]
    out += _py_function(model, "mass_matrix", "q", flat(model["H"]), "matrix",
                        "H(q), the n x n mass matrix.")
    if "C" in model:
        out += _py_function(model, "coriolis_matrix", "q, qd", flat(model["C"]), "matrix",
                            "C(q, qd) in Christoffel form (Hdot - 2C skew-symmetric).")
    out += _py_function(model, "coriolis", "q, qd", model["Cqd"], "vector",
                        "The vector C(q, qd) qd.")
    out += _py_function(model, "gravity", "q", model["g"], "vector", "g(q) = dV/dq.")
    out += ["def forward_dynamics(q, qd, tau):",
            '    """qdd = H^-1 (tau - C qd - g) by a linear solve."""',
            "    rhs = np.asarray(tau, dtype=float) - coriolis(q, qd) - gravity(q)",
            "    return np.linalg.solve(mass_matrix(q), rhs)", ""]
    return "\n".join(out)


def compile_python(source: str) -> dict[str, Callable]:
    """Execute generated source (our own output, never user text) into a namespace."""
    namespace: dict[str, Any] = {}
    exec(compile(source, "<rmfc derive>", "exec"), namespace)  # noqa: S102
    return namespace


# ----------------------------------------------------------------------------------------
_SYMPY_OPS = {"+": lambda a: sp.Add(*a), "*": lambda a: sp.Mul(*a),
              "^": lambda a: sp.Pow(a[0], a[1]), "sin": lambda a: sp.sin(a[0]),
              "cos": lambda a: sp.cos(a[0])}


def _sympy_number(x: float | int) -> sp.Expr:
    return sp.Integer(x) if isinstance(x, int) else sp.Float(x)


def to_latex(model: dict, title: str, inline_below: int = 3) -> str:
    """LaTeX of H, C qd and g. Small models (n < ``inline_below``) are shown inlined and
    trigsimp'ed (cheap there); larger ones as their list of shared subexpressions, because
    inlining them is exactly the expression swell the derivation avoids."""
    n = model["n"]
    sym = {f"q{j}": sp.Symbol(f"q_{{{j + 1}}}") for j in range(n)}
    sym.update({f"qd{j}": sp.Symbol(rf"\dot{{q}}_{{{j + 1}}}") for j in range(n)})
    inline = n < inline_below
    env: dict[str, Any] = dict(sym)
    lines = [f"% {title}: H(q) \\ddot q + C(q, \\dot q)\\dot q + g(q) = \\tau (derived by "
             "rmfc-codegen)"]
    body = []
    for i, (name, node) in enumerate(model["assign"]):
        value = _evaluate(node, env, _sympy_number, _SYMPY_OPS)
        if inline:
            env[name] = value
        else:
            w = sp.Symbol(f"w_{{{i}}}")
            env[name] = w
            body.append(f"{sp.latex(w)} &= {sp.latex(value, full_prec=False)} \\\\")

    def show(node: Node) -> str:
        value = _evaluate(node, env, _sympy_number, _SYMPY_OPS)
        if inline:
            value = sp.trigsimp(sp.expand(value))
        return sp.latex(value, full_prec=False)

    H = "\\\\ ".join(" & ".join(show(e) for e in row) for row in model["H"])
    cqd = "\\\\ ".join(show(e) for e in model["Cqd"])
    g = "\\\\ ".join(show(e) for e in model["g"])
    if body:
        lines += ["\\begin{align*}", *body, "\\end{align*}"]
    lines += ["\\begin{align*}",
              f"H(q) &= \\begin{{bmatrix}} {H} \\end{{bmatrix}} \\\\",
              f"C(q, \\dot q)\\,\\dot q &= \\begin{{bmatrix}} {cqd} \\end{{bmatrix}} \\\\",
              f"g(q) &= \\begin{{bmatrix}} {g} \\end{{bmatrix}}",
              "\\end{align*}", ""]
    return "\n".join(lines)


def is_finite_model(model: dict) -> bool:
    """Every number in the model is finite (a guard against a corrupt cache entry)."""
    def ok(node: Node) -> bool:
        if isinstance(node, list):
            return all(ok(a) for a in node[1:])
        return isinstance(node, str) or math.isfinite(node)

    return all(ok(e) for _, e in model["assign"])
