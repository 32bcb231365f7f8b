"""`rmfc check` and `rmfc derive`: the derive stage on the command line.

`check` validates each file and then derives it (disk-cached) to check that its mass matrix
is invertible within the joint ranges (`derive.singular`); `derive` refuses an arm whose
derivation would not finish in minutes (`guards.check_derivable`) and says that it is
deriving before the work starts."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import derive
from derive.model import to_latex
from derive.singular import mass_matrix_problems
from rmfc_codegen.cli import guards
from rmfc_codegen.cli.common import add_selection_arguments, arm_limits, selection_of
from rmfc_codegen.design.reference import joint_ranges
from rmfc_codegen.errors import RmfcError, UserError


def add_commands(sub: argparse._SubParsersAction) -> None:
    """Register ``check`` and ``derive`` on the `rmfc` subparsers."""
    shipped = ", ".join(derive.shipped_arms())

    check = sub.add_parser(
        "check", help="validate arm description files",
        description="Report every problem of each arm file at once (exit 2 if any). "
                    f"ARM is a TOML or URDF file or a shipped arm name ({shipped}).")
    check.add_argument("arms", nargs="+", metavar="ARM")
    add_selection_arguments(check)
    check.set_defaults(func=check_command)

    der = sub.add_parser(
        "derive", help="derive an arm's dynamics, print a summary, write LaTeX / Python",
        description="Derive H(q), C(q, qd), g(q) by Lagrange's method and translate them to "
                    "CasADi; print n, operation counts and times. ARM is a TOML or URDF file or a "
                    f"shipped arm name ({shipped}).")
    der.add_argument("arm", metavar="ARM")
    add_selection_arguments(der)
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
        problems = _problems(path, args) or _model_problems(path, args)
        if problems:
            bad += 1
            print(f"{path}: {len(problems)} problem{'s' if len(problems) > 1 else ''}",
                  file=sys.stderr)
            for p in problems:
                print(f"  {p}", file=sys.stderr)
        else:
            arm = derive.load_any(path, **selection_of(args))
            print(f"{path}: ok ({arm.kind}, n = {arm.n}, joints {', '.join(arm.joint_types)})")
    return 2 if bad else 0


def _problems(path: Path, args: argparse.Namespace) -> list[str]:
    """Every problem of a TOML arm file; a URDF's loader stops at its first problem."""
    if path.suffix.lower() != ".urdf" and not selection_of(args):
        return derive.check_file(path)
    try:
        derive.load_any(path, **selection_of(args))
    except derive.ArmError as exc:
        return [str(exc)]
    return []


def _model_problems(path: Path, args: argparse.Namespace) -> list[str]:
    """What only the derived model shows: an arm too large to derive, a singular H(q)."""
    try:
        arm = derive.load_any(path, **selection_of(args))
        guards.check_derivable(arm)
        ranges = joint_ranges(arm.joint_types, arm_limits(arm))
    except (RmfcError, derive.ArmError) as exc:
        return [str(exc)]
    return mass_matrix_problems(arm, derive.derive_dynamics(arm), ranges)


def _write(path: str, text: str, what: str) -> None:
    try:
        Path(path).write_text(text, encoding="utf-8")
    except OSError as exc:
        raise UserError(f"--{what} {path}: cannot write ({exc.strerror})") from None


def derive_command(args: argparse.Namespace) -> int:
    """Derive, print sizes and times, write the LaTeX / Python files asked for."""
    try:
        arm = derive.load_any(derive.arm_path(args.arm), **selection_of(args))
    except derive.ArmError as exc:
        raise UserError(str(exc)) from None
    guards.check_derivable(arm)
    if guards.derive_estimate(arm.n) > 2.0:
        print(f"deriving {arm.n} joints (about {guards.derive_estimate(arm.n):.0f} s at most "
              "from a clean cache) ...", file=sys.stderr, flush=True)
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
