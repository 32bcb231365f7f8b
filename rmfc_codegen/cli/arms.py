"""`rmfc generate` and `rmfc simulate`: the RMFC of any arm, generated or run.

Both set the arm up (`experiments.setup`: derive it, configure the controller from its own
model); `generate` builds, generates and compiles it, `simulate` runs it as an experiment of
the one runner (`experiments.presets.arm_experiment`) and writes it with the one writer.
"""

from __future__ import annotations

import argparse
import time

from rmfc_codegen.cli.common import prepare_output_dir
from rmfc_codegen.design import DEFAULT_LABELS, PATH_HORIZON, VARTHETA_FACTOR, rules_per_joint
from rmfc_codegen.errors import UserError
from rmfc_codegen.experiments import metrics, presets, runner, setup, writer
from rmfc_codegen.experiments.experiment import CONTINUOUS_BACKENDS, check_experiment

THETA0_CHOICES = ("nominal", "random")


def _common_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("arm", metavar="ARM",
                   help="arm file (.toml or .urdf) or the name of a shipped arm")
    p.add_argument("--rule-base", choices=("grid", "per-joint"), default="per-joint",
                   help="grid: the paper's K^(2n) rules (n <= 3); per-joint: joint i's rules "
                        "read (q_i, qd_i), K^2 rules (default)")
    p.add_argument("--labels", type=int, default=DEFAULT_LABELS, metavar="K",
                   help=f"membership functions per input (default {DEFAULT_LABELS})")
    p.add_argument("--reference", metavar="FILE",
                   help="TOML file overriding the reference model (fields l1, l2, amplitude, "
                        "frequency, phase, q0, qd0: a list per joint or one number)")
    p.add_argument("--noise", action="store_true",
                   help="measurement noise on (uniform in [-0.056, 0.05], paper)")
    p.add_argument("--no-disturbance", action="store_true",
                   help="no disturbance (default: eq. 32's kind, scaled to the arm)")
    p.add_argument("--step", type=float, default=None,
                   help="RK4 step in s (default: chosen from the robust term's size)")
    p.add_argument("--seed", type=int, default=0, help="theta0 and noise seed (default 0)")
    p.add_argument("--vartheta-factor", type=float, default=VARTHETA_FACTOR, metavar="F",
                   help=f"vartheta0 = F max |z_i| / phi (default {VARTHETA_FACTOR}, spec "
                        "Sec. 4; about 4 under measurement noise)")


def add_commands(sub: argparse._SubParsersAction) -> None:
    """Register `rmfc generate` and `rmfc simulate`."""
    gen = sub.add_parser(
        "generate", help="derive, build, generate and compile the RMFC of any arm",
        description="Derive the arm's dynamics, configure the RMFC for it (reference model, "
                    "labels and open parameters from its joint ranges and model), build the "
                    "closed loop, generate its C and compile it; print what was made.")
    _common_arguments(gen)
    gen.add_argument("--out", metavar="DIR", help="write the generated C and generate.json")
    gen.set_defaults(func=generate_command)

    sim = sub.add_parser(
        "simulate", help="run the closed loop of any arm (outputs as `rmfc paper`)",
        description="Run the RMFC closed loop of an arm; write results.npz, summary.json, "
                    "run.json, the figures of `rmfc paper` and joints.png into --out.")
    _common_arguments(sim)
    sim.add_argument("--out", metavar="DIR", default=None,
                     help="output directory (default rmfc-simulate-<arm>)")
    sim.add_argument("--horizon", type=float, default=PATH_HORIZON, help="seconds (default 20)")
    sim.add_argument("--theta0", choices=THETA0_CHOICES, default="nominal",
                     help="nominal: least squares on the arm's own model (default); random: "
                          "beta ~ U(-10, 10), omega uniform over its box")
    sim.add_argument("--offset", type=float, default=0.0,
                     help="start the plant at q_M(0) + OFFSET on every joint (default 0)")
    sim.add_argument("--backend", choices=CONTINUOUS_BACKENDS, default=None,
                     help="vm, integrator, driver or numpy (default: the fastest available)")
    sim.add_argument("--quiet", action="store_true", help="no progress bar")
    sim.set_defaults(func=simulate_command)


def _setup_from(args: argparse.Namespace) -> setup.ArmSetup:
    if isinstance(args.seed, int) and args.seed < 0:
        raise UserError(f"--seed must be a non-negative integer, got {args.seed!r}")
    return setup.setup_arm(setup.resolve_arm(args.arm), rule_base=args.rule_base,
                           labels=args.labels, reference_file=args.reference, noise=args.noise,
                           disturbance=not args.no_disturbance, seed=args.seed, step=args.step,
                           vartheta_factor=args.vartheta_factor)


def generate_command(args: argparse.Namespace) -> int:
    """Set up, build, generate, compile; print the report."""
    if args.out is not None:
        prepare_output_dir(args.out)
    made = setup.generate_arm(_setup_from(args), args.out)
    print(setup.format_generate_report(made.report))
    return 0


def simulate_command(args: argparse.Namespace) -> int:
    """Set up, run as an experiment, write, print the per-joint table."""
    arm_setup = _setup_from(args)
    experiment = check_experiment(presets.arm_experiment(
        arm_setup, horizon=args.horizon, theta0=args.theta0, seed=args.seed,
        offset=args.offset, backend=args.backend))
    out = prepare_output_dir(args.out or f"rmfc-simulate-{setup.c_name(arm_setup.name)}")
    start = time.perf_counter()
    result = runner.run(experiment, progress=not args.quiet)
    meta = {"arm": arm_setup.name, "arm_file": str(setup.resolve_arm(args.arm)),
            **presets.describe(experiment), "theta0": args.theta0,
            "backend": args.backend or "default", "rule_base": arm_setup.config.rule_base,
            "rules_per_joint": rules_per_joint(arm_setup.config.rule_base, arm_setup.config.n,
                                               args.labels),
            "seconds": round(time.perf_counter() - start, 3), "ranges": arm_setup.ranges,
            "config": repr(arm_setup.config)}
    written = writer.write_results(out, [result], meta, joints_title=arm_setup.name)
    writer.write_text(out / "config.txt", repr(arm_setup.config) + "\n")
    first, last = metrics.convergence(result.trajectory)
    print(f"arm {arm_setup.name}: n = {arm_setup.config.n}, rule base "
          f"{arm_setup.config.rule_base}, step {arm_setup.step:g} s, {args.horizon:g} s in "
          f"{result.seconds:.1f} s")
    print(writer.format_joint_table(result.summary, first, last))
    figures = [p.name for p in written if p.suffix == ".png"]
    print(f"written to {out.resolve()} ({', '.join(figures)})")
    return 0 if result.summary["finite"] else 1
