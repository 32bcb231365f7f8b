"""`python -m rmfc_codegen.export --update-generated`: rewrite the committed `generated/`
packages from the current code (`golden.update_generated`)."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from rmfc_codegen.export.golden import GENERATED_DIR, update_generated


def main(argv: Sequence[str] | None = None) -> int:
    """`python -m rmfc_codegen.export --update-generated [--root DIR]`."""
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
