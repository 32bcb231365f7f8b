"""`rmfc export-c`: the RMFC of an arm as an embedded C99 package (`rmfc_codegen.export`)."""

from __future__ import annotations

import argparse

from rmfc_codegen import export
from rmfc_codegen.cli.common import prepare_output_dir
from rmfc_codegen.config import RULE_BASES


def add_commands(sub: argparse._SubParsersAction) -> None:
    """Register `rmfc export-c`."""
    p = sub.add_parser(
        "export-c",
        help="write the RMFC of an arm as an embedded C99 package",
        description="Embedded C export of the RMFC: a C99 controller package (header, "
                    "source, Makefile, CMakeLists.txt, README, example) that firmware calls "
                    "once per sample period.",
    )
    p.add_argument("arm", help="arm file (.toml or .urdf) or the name of a shipped arm")
    p.add_argument("--out", required=True, help="output directory (created)")
    p.add_argument("--precision", choices=export.PRECISIONS, default="double")
    p.add_argument("--sample-time", type=float, default=export.DEFAULT_SAMPLE_TIME,
                   help=f"sample period Ts in s (default {export.DEFAULT_SAMPLE_TIME:g})")
    p.add_argument("--prefix", default=export.DEFAULT_PREFIX,
                   help=f"C name prefix and file name (default {export.DEFAULT_PREFIX})")
    p.add_argument("--rule-base", choices=RULE_BASES, default="grid")
    p.add_argument("--seed", type=int, default=export.DEFAULT_SEED,
                   help="seed of the random theta0")
    p.add_argument("--theta0", choices=export.THETA0_SOURCES, default="random",
                   help="random (paper Section V) or fitted to the arm file's model (Remark 4)")
    p.set_defaults(func=export_command)


def export_command(args: argparse.Namespace) -> int:
    """Validate the options, export, write the files, print what was written."""
    options = export.validate_options(export.ExportOptions(
        prefix=args.prefix, precision=args.precision, sample_time=args.sample_time,
        rule_base=args.rule_base, seed=args.seed, theta0=args.theta0))
    files = export.export_arm(args.arm, options)
    out = prepare_output_dir(args.out)
    for written in export.write_package(files, out):
        print(written)
    return 0
