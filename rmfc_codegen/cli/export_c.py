"""`rmfc export-c`: the RMFC of an arm as an embedded C99 package (`rmfc_codegen.export`)."""

from __future__ import annotations

import argparse
import sys

from rmfc_codegen import export
from rmfc_codegen.cli.common import (
    add_controller_arguments,
    add_force_argument,
    claim_output_dir,
    prepare_output_dir,
)
from rmfc_codegen.discrete import NOISY_SLIDING_TIME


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
    p.add_argument("--prefix", default=export.DEFAULT_PREFIX,
                   help=f"C name prefix and file name (default {export.DEFAULT_PREFIX})")
    p.add_argument("--max-state-bytes", type=int, default=export.DEFAULT_MAX_STATE_BYTES,
                   help="warn if NAME_state is larger (default "
                        f"{export.DEFAULT_MAX_STATE_BYTES}); also warns if the estimated "
                        "step is longer than the sample period")
    gate = p.add_argument_group("plausibility gate of the exported step (per joint)")
    gate.add_argument("--q-min", type=float, nargs="+", metavar="Q",
                      help="lowest accepted q (default: the joint's range widened by 10 %% of "
                           "its width)")
    gate.add_argument("--q-max", type=float, nargs="+", metavar="Q",
                      help="highest accepted q (default: as --q-min)")
    gate.add_argument("--qd-max", type=float, nargs="+", metavar="QD",
                      help="largest accepted |qd| (default: 4 x the reference model's peak "
                           "speed)")
    gate.add_argument("--dq-max", type=float, nargs="+", metavar="DQ",
                      help="largest accepted jump of q between samples (default: 20 x the "
                           "default qd_max x Ts)")
    step = p.add_argument_group("the step's discretisation and actuators (issue 11)")
    step.add_argument("--discretisation", choices=export.DISCRETISATIONS,
                      default=export.DEFAULT_DISCRETISATION,
                      help="the robust term per sample: implicit (backward Euler, default) or "
                           "explicit; docs/discrete-rmfc.md")
    step.add_argument("--effort", type=float, nargs="+", metavar="LIMIT",
                      help="per-joint torque limits (N m or N) the step clamps tau to, "
                           "holding the adaptation of a clamped joint (default: the arm's "
                           "effort fields where every joint has one)")
    step.add_argument("--no-effort-clamp", action="store_true",
                      help="never clamp tau (default: clamp where limits are known)")
    step.add_argument("--delay", type=int, default=0, metavar="SAMPLES",
                      help="the firmware's computation delay in samples the implicit step "
                           "is designed for (default 0)")
    step.add_argument("--velocity-filter", type=float, default=0.0, metavar="SECONDS",
                      help="time constant of the firmware's velocity filter the implicit "
                           "step is designed for (default 0: measured qd)")
    step.add_argument("--sliding-time", type=float, default=0.0, metavar="SECONDS",
                      help="the implicit robust term removes the predicted sliding error "
                           "over this time (default 0: in one sample, deadbeat; for noisy "
                           f"sensors {NOISY_SLIDING_TIME:g}, docs/discrete-rmfc.md, Noise)")
    add_controller_arguments(p)
    add_force_argument(p)
    p.set_defaults(func=export_command)


def _per_joint(values: list[float] | None) -> tuple[float, ...] | None:
    return tuple(values) if values else None


def export_command(args: argparse.Namespace) -> int:
    """Validate the options, export, write the files, print what was written."""
    options = export.validate_options(export.ExportOptions(
        prefix=args.prefix, precision=args.precision, sample_time=args.sample_time,
        rule_base=args.rule_base, seed=args.seed, theta0=args.theta0,
        q_min=_per_joint(args.q_min), q_max=_per_joint(args.q_max),
        qd_max=_per_joint(args.qd_max), dq_max=_per_joint(args.dq_max),
        discretisation=args.discretisation, effort=_per_joint(args.effort),
        effort_clamp=not args.no_effort_clamp, delay=args.delay,
        velocity_filter=args.velocity_filter, sliding_time=args.sliding_time,
        vartheta_leak=args.vartheta_leak, omega_min=_per_joint(args.omega_min)))
    prepare_output_dir(args.out)  # a bad --out fails before the export's work
    report = export.export_report(args.arm, options, args.max_state_bytes)
    files = report.files
    for warning in report.warnings:
        print(f"warning: {warning}", file=sys.stderr)
    claim = claim_output_dir(args.out, "export-c", sorted(files), force=args.force)
    written = export.write_package(files, claim.path)
    claim.commit(written)
    for path in written:
        print(path)
    return 0
