"""`rmfc`: the command line, and the only place that parses arguments, prints errors and
chooses exit codes.

One module per group of subcommands, each a thin layer over the library: parse, build the
plain data (an `Experiment`, `ExportOptions`), call the stage, print.
- `derive_commands`: `rmfc check`, `rmfc derive` (the derive stage);
- `paper`: `rmfc paper` (the paper's Section V);
- `arms`: `rmfc generate`, `rmfc simulate` (any arm);
- `sampled`: `rmfc sampled` (the exported step once per sample period);
- `export_c`: `rmfc export-c` (the embedded C package).
Every error of the user's input (`rmfc_codegen.errors.RmfcError`, `derive.ArmError`) is one
line on stderr and exit code 2; a C compiler that fails (`compile.CompileError`: not the
user's input, but their machine's set-up) is one line naming the compiler and its log, exit
code 1; Ctrl-C stops with exit code 130 and no traceback. Negative numbers in scientific
notation (`--step -1e-5`) are values, not options.
"""

from __future__ import annotations

import argparse
import os
import re
import sys
from collections.abc import Sequence

import derive
from rmfc_codegen.cli import arms, campaign, derive_commands, export_c, paper, sampled
from rmfc_codegen.compile import CompileError
from rmfc_codegen.errors import RmfcError, UserError

__all__ = ["UserError", "build_parser", "main"]

EXIT_USER_ERROR = 2
EXIT_FAILED = 1  # the machine, not the input: a compiler that fails
EXIT_INTERRUPTED = 130  # 128 + SIGINT, as a shell reports it


class _Parser(argparse.ArgumentParser):
    """argparse, with its usage errors reported like ours: one line, exit code 2; and a
    negative number in any notation (-1e-5, -.5, -3) read as a value."""

    def __init__(self, *args: object, **kwargs: object) -> None:
        super().__init__(*args, **kwargs)
        self._negative_number_matcher = re.compile(
            r"^-(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?$|^-(inf|nan)$")

    def error(self, message: str) -> None:  # argparse's hook; it must not return
        self.exit(EXIT_USER_ERROR, f"{self.prog}: {message}\n")


def build_parser() -> argparse.ArgumentParser:
    """The `rmfc` parser with every subcommand."""
    parser = _Parser(prog="rmfc", description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    for group in (derive_commands, paper, arms, export_c, sampled, campaign):
        group.add_commands(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run one command; returns its exit code."""
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (RmfcError, derive.ArmError) as exc:
        print(f"rmfc {args.command}: {exc}", file=sys.stderr)
        return EXIT_USER_ERROR
    except CompileError as exc:
        said = exc.stderr.strip().splitlines()
        print(f"rmfc {args.command}: the C compiler (CC={os.environ.get('CC', 'cc')}) failed "
              f"on {exc.path}: {said[0] if said else 'no message'}; set CC to a working C "
              "compiler, or simulate with --backend vm", file=sys.stderr)
        return EXIT_FAILED
    except KeyboardInterrupt:
        print(f"rmfc {args.command}: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except BrokenPipeError:
        # `rmfc ... | head` closed our stdout: not an error of ours. Point stdout at devnull so
        # the interpreter's final flush does not raise a second time.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0


if __name__ == "__main__":
    sys.exit(main())
