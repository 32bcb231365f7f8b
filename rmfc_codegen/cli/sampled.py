"""`rmfc sampled`: the sampled-data loop, the exported step once per sample period against
the CVODES plant (`experiments.presets.sampled_experiment`, the one runner and writer)."""

from __future__ import annotations

import argparse
import time

from rmfc_codegen import export
from rmfc_codegen.cli.common import load_arm_argument, prepare_output_dir
from rmfc_codegen.config import RULE_BASES
from rmfc_codegen.experiments import presets, runner, writer
from rmfc_codegen.experiments.experiment import SAMPLED_CONTROLLERS, check_experiment


def add_commands(sub: argparse._SubParsersAction) -> None:
    """Register `rmfc sampled`."""
    p = sub.add_parser(
        "sampled",
        help="sampled-data closed loop: CVODES plant, controller once per sample period",
        description="Sampled-data simulation: the plant in continuous time, the controller "
                    "(the exported C step, or the same step in CasADi) once per period.",
    )
    p.add_argument("arm", help="arm file (.toml or .urdf) or shipped arm name of the plant")
    p.add_argument("--horizon", type=float, default=presets.DEFAULT_HORIZON,
                   help="simulated time in s (default 20)")
    p.add_argument("--controller", choices=SAMPLED_CONTROLLERS, default="exported")
    p.add_argument("--precision", choices=export.PRECISIONS, default="double")
    p.add_argument("--sample-time", type=float, default=export.DEFAULT_SAMPLE_TIME,
                   help=f"sample period in s (default {export.DEFAULT_SAMPLE_TIME:g})")
    p.add_argument("--rule-base", choices=RULE_BASES, default="grid")
    p.add_argument("--seed", type=int, default=export.DEFAULT_SEED)
    p.add_argument("--theta0", choices=export.THETA0_SOURCES, default="random")
    p.add_argument("--noise", action="store_true", help="measurement noise of config.noise")
    p.add_argument("--out", metavar="DIR",
                   help="write results.npz, summary.json, run.json, the figures and "
                        "results.csv (t, q, qd, qM, tau, status) into DIR")
    p.set_defaults(func=sampled_command)


def sampled_command(args: argparse.Namespace) -> int:
    """Run the sampled-data loop, print the tracking error, write the results if asked."""
    _, arm = load_arm_argument(args.arm)
    experiment = check_experiment(presets.sampled_experiment(
        arm, horizon=args.horizon, sample_time=args.sample_time, controller=args.controller,
        precision=args.precision, rule_base=args.rule_base, theta0=args.theta0,
        seed=args.seed, noise=args.noise))
    out = prepare_output_dir(args.out) if args.out else None
    start = time.perf_counter()
    result = runner.run(experiment)
    periods = len(result.trajectory.tau)
    label = (f"{args.controller} controller ({args.precision}), Ts = "
             f"{experiment.loop.sample_time} s, {periods} periods")
    print(writer.format_sampled(result.summary, label))
    if out is not None:
        meta = {**presets.describe(experiment), "seconds": round(time.perf_counter() - start, 3),
                "config": repr(experiment.config)}
        writer.write_results(out, [result], meta, csv=True)
        print(f"written to {out.resolve()}")
    return 0
