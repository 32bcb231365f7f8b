"""`rmfc sampled`: the sampled-data loop, the exported step once per sample period against
the CVODES plant (`experiments.presets.sampled_experiment`, the one runner and writer)."""

from __future__ import annotations

import argparse
import time

from rmfc_codegen.cli.common import (
    add_controller_arguments,
    add_force_argument,
    add_plant_arguments,
    add_selection_arguments,
    centred_arms,
    claim_output_dir,
    float_argument,
    load_arm_argument,
)
from rmfc_codegen.discrete import NOISY_SLIDING_TIME
from rmfc_codegen.experiments import presets, runner, writer
from rmfc_codegen.experiments.experiment import (
    DEFAULT_DISCRETISATION,
    DISCRETISATIONS,
    PLANT_ENGINES,
    PLANT_SOLVERS,
    SAMPLED_CONTROLLERS,
    check_experiment,
)

DEFAULT_CONTROLLER = "casadi"  # `rmfc sampled --controller`: the step in CasADi's VM


def add_commands(sub: argparse._SubParsersAction) -> None:
    """Register `rmfc sampled`."""
    p = sub.add_parser(
        "sampled",
        help="sampled-data closed loop: CVODES plant, controller once per sample period",
        description="Sampled-data simulation: the plant in continuous time, the controller "
                    "(the exported C step, or the same step in CasADi) once per period.",
    )
    p.add_argument("arm", help="arm file (.toml or .urdf) or shipped arm name: the design "
                               "model the controller is built and theta0 fitted on")
    add_selection_arguments(p)
    p.add_argument("--horizon", type=float_argument, default=presets.DEFAULT_HORIZON,
                   help="simulated time in s (default 20)")
    p.add_argument("--controller", choices=SAMPLED_CONTROLLERS, default=None,
                   help="exported C step or the same step in CasADi (default casadi; "
                        "exported: the package of `rmfc export-c`, compiled for this machine)")
    p.add_argument("--discretisation", choices=DISCRETISATIONS, default=None,
                   help="the robust term per sample: implicit (backward Euler, default) or "
                        "explicit, in either controller; docs/discrete-rmfc.md")
    add_plant_arguments(p)
    p.add_argument("--effort", type=float_argument, nargs="+", metavar="LIMIT",
                   help="per-joint torque limits (N m or N) tau is clamped to (default: the "
                        "plant arm's effort fields where every joint has one)")
    p.add_argument("--no-effort-clamp", action="store_true",
                   help="never clamp tau (default: clamp where limits are known)")
    p.add_argument("--quantisation", type=int, metavar="COUNTS",
                   help="encoder counts per revolution; qd from the quantised q by a "
                        "filtered backward difference (default: exact q, qd)")
    p.add_argument("--delay", type=int, default=0, metavar="SAMPLES",
                   help="computation delay in samples before tau applies (default 0)")
    p.add_argument("--sliding-time", type=float_argument, default=None, metavar="SECONDS",
                   help="the implicit robust term removes the predicted sliding error over "
                        f"this time (default: {NOISY_SLIDING_TIME:g} with --noise, else 0: "
                        "deadbeat; docs/discrete-rmfc.md, Noise)")
    add_controller_arguments(p)
    p.add_argument("--plant-solver", choices=PLANT_SOLVERS, default=None,
                   help="the derive plant between samples: rk4 (8 fixed steps a period; with "
                        "--controller exported the whole loop runs in C) or cvodes (default: "
                        "rk4 for the exported controller without Coulomb friction, else "
                        "cvodes)")
    p.add_argument("--plant-engine", choices=PLANT_ENGINES, default="derive",
                   help="derive: the plant is derive's model by CVODES (default); pinocchio: "
                        "Pinocchio's forward dynamics of the plant's URDF (pip install "
                        "'rmfc-codegen[plant]'), dynamics the controller was not derived from")
    p.add_argument("--noise", action="store_true", help="measurement noise of config.noise")
    p.add_argument("--out", metavar="DIR",
                   help="write results.npz, summary.json, run.json, the figures and "
                        "results.csv (t, q, qd, qM, tau, status) into DIR")
    add_force_argument(p)
    p.set_defaults(func=sampled_command)


def resolve_discretisation(controller: str | None,
                           discretisation: str | None) -> tuple[str, str]:
    """(controller, discretisation) with the defaults filled in: the CasADi controller
    (`DEFAULT_CONTROLLER`) and the implicit step (`DEFAULT_DISCRETISATION`), the same in
    the exported C and in CasADi (issue 11)."""
    return (DEFAULT_CONTROLLER if controller is None else controller,
            DEFAULT_DISCRETISATION if discretisation is None else discretisation)


def sampled_command(args: argparse.Namespace) -> int:
    """Run the sampled-data loop, print the tracking error, write the results if asked."""
    _, arm = load_arm_argument(args.arm, args=args)
    plant = None if args.plant is None else load_arm_argument(args.plant, "--plant",
                                                              args=args)[1]
    args.controller, args.discretisation = resolve_discretisation(args.controller,
                                                                  args.discretisation)
    arm, plant, zeros = centred_arms(arm, presets.default_plant(arm) if plant is None else plant)
    experiment = check_experiment(presets.sampled_experiment(
        arm, horizon=args.horizon, sample_time=args.sample_time, controller=args.controller,
        precision=args.precision, rule_base=args.rule_base, theta0=args.theta0,
        seed=args.seed, noise=args.noise, plant_engine=args.plant_engine, plant=plant,
        payload=args.payload, mass_scale=args.mass_scale,
        discretisation=args.discretisation, effort=args.effort,
        effort_clamp=not args.no_effort_clamp, quantisation=args.quantisation,
        delay=args.delay, viscous=args.viscous, coulomb=args.coulomb,
        armature=args.armature, vartheta_leak=args.vartheta_leak, omega_min=args.omega_min,
        plant_solver=args.plant_solver, sliding_time=args.sliding_time))
    claim = None
    if args.out:
        claim = claim_output_dir(args.out, "sampled", writer.planned_files(
            [experiment.name], continuous=args.controller == "casadi", csv=True),
            force=args.force)
    start = time.perf_counter()
    result = runner.run(experiment)
    periods = len(result.trajectory.tau)
    label = (f"{args.controller} controller ({args.precision}, {args.discretisation}), Ts = "
             f"{experiment.loop.sample_time} s, {periods} periods")
    print(writer.format_sampled(result.summary, label))
    if claim is not None:
        meta = {**presets.describe(experiment), "seconds": round(time.perf_counter() - start, 3),
                "config": repr(experiment.config), "joint_zeros": list(zeros)}
        claim.commit(writer.write_results(claim.path, [result], meta, csv=True))
        print(f"written to {claim.path.resolve()}")
    return 0
