"""`rmfc`: the command line over the pipeline derive -> build -> generate -> compile ->
simulate/export. Each subcommand is a thin layer: it parses, calls one stage, prints."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence


class UserError(Exception):
    """A problem with the user's input: printed as one message, never as a traceback."""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="rmfc", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)

    # --- derive stage: rmfc check, rmfc derive ------------------------------------------
    # --- build / reproduce: rmfc paper --------------------------------------------------
    # --- export: rmfc export-c ----------------------------------------------------------
    del sub
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except UserError as exc:
        print(f"rmfc {args.command}: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
