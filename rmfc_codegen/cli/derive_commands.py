"""`rmfc check` and `rmfc derive`: the derive stage on the command line."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import derive
from derive.model import to_latex
from rmfc_codegen.errors import UserError


def add_commands(sub: argparse._SubParsersAction) -> None:
    """Register ``check`` and ``derive`` on the `rmfc` subparsers."""
    shipped = ", ".join(derive.shipped_arms())

    check = sub.add_parser(
        "check", help="validate arm description files",
        description="Report every problem of each arm file at once (exit 2 if any). "
                    f"ARM is a TOML or URDF file or a shipped arm name ({shipped}).")
    check.add_argument("arms", nargs="+", metavar="ARM")
    check.set_defaults(func=check_command)

    der = sub.add_parser(
        "derive", help="derive an arm's dynamics, print a summary, write LaTeX / Python",
        description="Derive H(q), C(q, qd), g(q) by Lagrange's method and translate them to "
                    "CasADi; print n, operation counts and times. ARM is a TOML or URDF file or a "
                    f"shipped arm name ({shipped}).")
    der.add_argument("arm", metavar="ARM")
    der.add_argument("--latex", metavar="FILE", help="write H, C qd, g as LaTeX")
    der.add_argument("--python", metavar="FILE",
                     help="write a standalone NumPy module (mass_matrix, coriolis, ...)")
    der.add_argument("--no-cache", action="store_true", help="derive afresh, store nothing")
    der.add_argument("--cache-dir", metavar="DIR",
                     help="cache directory (default $RMFC_CACHE_DIR/derive or "
                          "~/.cache/rmfc-codegen/derive)")
    der.set_defaults(func=derive_command)


def check_command(args: argparse.Namespace) -> int:
    """Every problem of every arm file; exit 2 if any file has one."""
    bad = 0
    for spec in args.arms:
        path = derive.arm_path(spec)
        problems = _problems(path)
        if problems:
            bad += 1
            print(f"{path}: {len(problems)} problem{'s' if len(problems) > 1 else ''}",
                  file=sys.stderr)
            for p in problems:
                print(f"  {p}", file=sys.stderr)
        else:
            arm = derive.load_any(path)
            print(f"{path}: ok ({arm.kind}, n = {arm.n}, joints {', '.join(arm.joint_types)})")
    return 2 if bad else 0


def _problems(path: Path) -> list[str]:
    """Every problem of a TOML arm file; a URDF's loader stops at its first problem."""
    if path.suffix.lower() != ".urdf":
        return derive.check_file(path)
    try:
        derive.load_urdf(path)
    except derive.ArmError as exc:
        return [str(exc)]
    return []


def _write(path: str, text: str, what: str) -> None:
    try:
        Path(path).write_text(text, encoding="utf-8")
    except OSError as exc:
        raise UserError(f"--{what} {path}: cannot write ({exc.strerror})") from None


def derive_command(args: argparse.Namespace) -> int:
    """Derive, print sizes and times, write the LaTeX / Python files asked for."""
    try:
        arm = derive.load_any(derive.arm_path(args.arm))
    except derive.ArmError as exc:
        raise UserError(str(exc)) from None
    start = time.perf_counter()
    dyn = derive.derive_dynamics(arm, cache=not args.no_cache, cache_dir=args.cache_dir)
    total = time.perf_counter() - start
    s = dyn.stats
    title = arm.name or Path(args.arm).stem
    print(f"arm {title}: {arm.kind}, n = {arm.n}, joints {', '.join(arm.joint_types)}")
    source = "cache hit" if s.cache_hit else "derived"
    print(f"  SymPy derivation {s.derive_seconds:.3f} s ({source}), CasADi + NumPy "
          f"translation {s.translate_seconds:.3f} s, total {total:.3f} s")
    print(f"  operations in the shared program: {s.operations}")
    print("  CasADi instructions: " + ", ".join(f"{k} {v}"
                                               for k, v in s.casadi_instructions.items()))
    if s.cache_path:
        print(f"  cache: {s.cache_path}")
    if args.latex:
        _write(args.latex, to_latex(dyn.model, title), "latex")
        print(f"  wrote LaTeX to {args.latex}")
    if args.python:
        _write(args.python, dyn.python_source, "python")
        print(f"  wrote Python to {args.python}")
    return 0
