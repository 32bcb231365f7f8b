"""`rmfc`: the command line over the pipeline derive -> build -> generate -> compile ->
simulate/export. Each subcommand is a thin layer: it parses, calls one stage, prints."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from rmfc_codegen.errors import UserError

__all__ = ["UserError", "build_parser", "main"]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="rmfc", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)

    # --- derive stage: rmfc check, rmfc derive ------------------------------------------
    from derive.commands import add_commands as add_derive_commands

    add_derive_commands(sub, UserError)
    # --- build / reproduce: rmfc paper --------------------------------------------------
    from rmfc_codegen.reproduce import add_commands as add_paper_commands

    add_paper_commands(sub, UserError)
    # --- arbitrary arms: rmfc generate, rmfc simulate (arms helper) ---------------------
    from rmfc_codegen.arms import add_commands as add_arm_commands

    add_arm_commands(sub, UserError)
    # --- export: rmfc export-c ----------------------------------------------------------
    from rmfc_codegen.export import add_commands as add_export_commands
    from rmfc_codegen.sampled import add_commands as add_sampled_commands

    add_export_commands(sub)
    add_sampled_commands(sub)
    del sub
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    from derive import ArmError
    from rmfc_codegen.config import ConfigError

    try:
        return int(args.func(args) or 0)
    except (UserError, ArmError, ConfigError) as exc:
        print(f"rmfc {args.command}: {exc}", file=sys.stderr)
        return 2
    except BrokenPipeError:
        # `rmfc ... | head` closed our stdout: not an error of ours. Point stdout at devnull so
        # the interpreter's final flush does not raise a second time.
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0


if __name__ == "__main__":
    sys.exit(main())
