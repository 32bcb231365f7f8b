"""`rmfc generate` and `rmfc simulate`: the RMFC of any arm, generated or run.

Both set the arm up (`experiments.setup`: derive it, configure the controller from its own
model); `generate` builds, generates and compiles it, `simulate` runs it as an experiment of
the one runner (`experiments.presets.arm_experiment`) and writes it with the one writer.
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import replace

from rmfc_codegen.cli import guards
from rmfc_codegen.cli.common import (
    OutputClaim,
    add_force_argument,
    add_plant_arguments,
    add_selection_arguments,
    announce_backend,
    arm_limits,
    centred_arms,
    claim_output_dir,
    float_argument,
    load_arm_argument,
)
from rmfc_codegen.design import DEFAULT_LABELS, PATH_HORIZON, VARTHETA_FACTOR, rules_per_joint
from rmfc_codegen.errors import UserError
from rmfc_codegen.experiments import metrics, presets, runner, setup, writer
from rmfc_codegen.experiments.experiment import (
    CONTINUOUS_BACKENDS,
    CONTINUOUS_METHODS,
    check_experiment,
    check_seed,
)

THETA0_CHOICES = ("nominal", "random")


def _common_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("arm", metavar="ARM",
                   help="arm file (.toml or .urdf) or the name of a shipped arm")
    add_selection_arguments(p)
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
    p.add_argument("--step", type=float_argument, default=None,
                   help="integration step in s (default: chosen from the robust term's "
                        "size, at most 1.5625e-05 with etd2)")
    p.add_argument("--seed", type=int, default=0, help="theta0 and noise seed (default 0)")
    p.add_argument("--vartheta-factor", type=float_argument, default=VARTHETA_FACTOR, metavar="F",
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
    add_force_argument(gen)
    gen.set_defaults(func=generate_command)

    sim = sub.add_parser(
        "simulate", help="run the closed loop of any arm (outputs as `rmfc paper`)",
        description="Run the RMFC closed loop of an arm; write results.npz, summary.json, "
                    "run.json, the figures of `rmfc paper` and joints.png into --out.")
    _common_arguments(sim)
    sim.add_argument("--out", metavar="DIR", default=None,
                     help="output directory (default rmfc-simulate-<arm>)")
    sim.add_argument("--horizon", type=float_argument, default=PATH_HORIZON,
                     help="seconds (default 20)")
    sim.add_argument("--theta0", choices=THETA0_CHOICES, default="nominal",
                     help="nominal: least squares on the arm's own model (default); random: "
                          "beta ~ U(-10, 10), omega uniform over its box")
    sim.add_argument("--offset", type=float_argument, default=0.0,
                     help="start the plant at q_M(0) + OFFSET on every joint (default 0)")
    sim.add_argument("--backend", choices=CONTINUOUS_BACKENDS, default=None,
                     help="vm, integrator, driver or numpy (default: the fastest available)")
    sim.add_argument("--method", choices=CONTINUOUS_METHODS, default=None,
                     help=f"integrator: etd2 (exponential in the tanh layer, converged; "
                          f"default on the backends driver and vm, at the arm's step or "
                          f"{presets.CONVERGED_STEP:g} s if smaller), rk4 (default on numpy "
                          f"and integrator) or ros2 (linearly implicit in the layer)")
    add_plant_arguments(sim)
    sim.add_argument("--quiet", action="store_true", help="no progress bar")
    add_force_argument(sim)
    sim.set_defaults(func=simulate_command)


def _setup_from(args: argparse.Namespace, arm: object, name: str) -> setup.ArmSetup:
    return setup.setup_for(arm, arm_limits(arm), rule_base=args.rule_base,
                           labels=args.labels, reference_file=args.reference, noise=args.noise,
                           disturbance=not args.no_disturbance, seed=args.seed, step=args.step,
                           name=name, vartheta_factor=args.vartheta_factor)


def _check_cheap(args: argparse.Namespace) -> tuple[str, object]:
    """What can be checked in milliseconds, before the derivation: the seed, the arm file,
    the size of the rule base. Returns (arm name, Arm)."""
    check_seed(args.seed)
    path, arm = load_arm_argument(args.arm, args=args)
    guards.check_size(arm, args.rule_base, args.labels)
    return arm.name or path.stem, arm


def generate_command(args: argparse.Namespace) -> int:
    """Set up, build, generate, compile; print the report."""
    name, arm = _check_cheap(args)
    claim: OutputClaim | None = None
    if args.out is not None:
        stem = setup.c_name(name)
        claim = claim_output_dir(args.out, "generate",
                                 [f"{stem}.c", f"{stem}_cdef.h", "generate.json"],
                                 force=args.force)
    rules = rules_per_joint(args.rule_base, arm.n, args.labels)
    slow = guards.derive_estimate(arm.n) > 2.0 or rules > 1000  # else done in ~2 s
    if slow:
        print(f"deriving and configuring {name} ...", file=sys.stderr, flush=True)
    arm_setup = _setup_from(args, centred_arms(arm, None)[0], name)
    if slow:
        print(f"building, generating and compiling {arm.n} joints, {rules:,} rules per "
              "joint ...", file=sys.stderr, flush=True)
    made = setup.generate_arm(arm_setup, None if claim is None else claim.path)
    if claim is not None:
        claim.commit(made.report["files"])
    print(setup.format_generate_report(made.report))
    return 0


def simulate_command(args: argparse.Namespace) -> int:
    """Set up, run as an experiment, write, print the per-joint table."""
    name, arm = _check_cheap(args)
    run_name = f"{args.theta0}-{'noise' if args.noise else 'clean'}"
    claim = claim_output_dir(args.out or f"rmfc-simulate-{setup.c_name(name)}", "simulate",
                             writer.planned_files([run_name], joints=True,
                                                  extra=["config.txt"]), force=args.force)
    plant = None if args.plant is None else load_arm_argument(args.plant, "--plant",
                                                              args=args)[1]
    presets.check_perturbation(args.payload, args.mass_scale)
    if plant is not None and plant.n != arm.n:
        raise UserError(f"--plant: {plant.n} joints, the design model {arm.n}: they must "
                        "be the same")
    model, plant, zeros = centred_arms(arm, presets.default_plant(arm) if plant is None else plant)
    arm_setup = _setup_from(args, model, name)
    guards.check_offset(args.offset, arm_setup.ranges)
    method, step = presets.simulate_method_step(args.method, args.backend, arm_setup.step,
                                                step_given=args.step is not None)
    experiment = check_experiment(presets.arm_experiment(
        replace(arm_setup, step=step), horizon=args.horizon, theta0=args.theta0,
        seed=args.seed, offset=args.offset, backend=args.backend, method=method, plant=plant,
        payload=args.payload, mass_scale=args.mass_scale, viscous=args.viscous,
        coulomb=args.coulomb, armature=args.armature))
    backend = announce_backend(args.backend)
    start = time.perf_counter()
    result = runner.run(experiment, progress=not args.quiet)
    meta = {"arm": arm_setup.name, "arm_file": str(setup.resolve_arm(args.arm)),
            **presets.describe(experiment), "theta0": args.theta0,
            "backend": backend, "rule_base": arm_setup.config.rule_base,
            "rules_per_joint": rules_per_joint(arm_setup.config.rule_base, arm_setup.config.n,
                                               args.labels),
            "seconds": round(time.perf_counter() - start, 3), "ranges": arm_setup.ranges,
            "config": repr(arm_setup.config), "joint_zeros": list(zeros)}
    out = claim.path
    written = writer.write_results(out, [result], meta, joints_title=arm_setup.name)
    written.append(writer.write_text(out / "config.txt", repr(arm_setup.config) + "\n"))
    claim.commit(written)
    first, last = metrics.convergence(result.trajectory)
    print(f"arm {arm_setup.name}: n = {arm_setup.config.n}, rule base "
          f"{arm_setup.config.rule_base}, step {arm_setup.step:g} s, {args.horizon:g} s in "
          f"{result.seconds:.1f} s")
    print(writer.format_joint_table(result.summary, first, last, horizon=args.horizon,
                                    joint_types=arm.joint_types))
    figures = [p.name for p in written if p.suffix == ".png"]
    print(f"written to {out.resolve()} ({', '.join(figures)})")
    failed = guards.run_failures(result.summary)
    if failed:
        print(f"rmfc simulate: the run failed: {failed}", file=sys.stderr)
        return 1
    return 0
