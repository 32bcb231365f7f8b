"""From an arm and the options to the files of its package: `export_package`, and
`export_arm` for an arm named on the command line.

Owns no equation; it chooses the controller and its constants: the configuration
(`config_for`: the paper's numbers for the paper's arm, else `rmfc_codegen.design`'s
defaults from the arm's joint ranges and model), theta0 (`make_theta0`: random from the
seed, paper Section V, or the nominal-model fit of Remark 4), the embedded step
(`step.embedded_step`, eqs. 3, 15, 24-28) and its reduced kernel (`kernel.casadi_kernel`,
single precision by `ctext.to_single_precision`), then hands `PackageData` to `files`.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from derive import ArmError, arm_path, arm_to_mapping, derive_dynamics, load_any, paper_arm
from rmfc_codegen import discrete
from rmfc_codegen.build import build_controller
from rmfc_codegen.config import RMFCConfig, paper_config
from rmfc_codegen.design import ArmSetupError, arm_config, joint_ranges
from rmfc_codegen.errors import ExportOptionsError
from rmfc_codegen.export.ctext import to_single_precision
from rmfc_codegen.export.files import PackageData, render_package
from rmfc_codegen.export.kernel import casadi_kernel
from rmfc_codegen.export.limits import (
    LIMIT_FIELDS,
    Limits,
    apply_overrides,
    default_limits,
    phase_increments,
    reference_periods,
)
from rmfc_codegen.export.options import ExportOptions, validate_options
from rmfc_codegen.export.resources import (
    DEFAULT_MAX_STATE_BYTES,
    Resources,
    budget_warnings,
    cross_figures,
    operation_counts,
    state_bytes,
    time_estimates,
)
from rmfc_codegen.export.step import MU_FLOOR, embedded_step, state_size
from rmfc_codegen.initialise import nominal_theta0, random_theta0


def is_paper_arm(arm: object) -> bool:
    """True for the paper's two-link arm (Table I, real or nominal parameters)."""
    mine = arm_to_mapping(arm)
    return any(mine == arm_to_mapping(paper_arm(nominal=nom)) for nom in (False, True))


def arm_joint_ranges(arm: object) -> tuple[tuple[float, float], ...]:
    """(lower, upper) of each joint: the arm's own position limits where it gives any, else
    `design.joint_ranges`' defaults (+-pi revolute, +-0.25 m prismatic)."""
    limits = tuple(getattr(link, "range", None) for link in arm.links)
    return joint_ranges(arm.joint_types, limits if any(limits) else None)


def config_for(arm: object, options: ExportOptions) -> RMFCConfig:
    """The controller configuration of the export: the paper's numbers for the paper's arm
    (with the chosen rule base), else the defaults `rmfc_codegen.design` derives from the
    arm's own joint ranges and model (reference model, labels, open parameters)."""
    if is_paper_arm(arm):
        config = paper_config(rule_base=options.rule_base)
    else:
        try:
            ranges = arm_joint_ranges(arm)
            config, _, _ = arm_config(derive_dynamics(arm), ranges, rule_base=options.rule_base)
        except (ArmSetupError, ValueError) as exc:
            raise ExportOptionsError(f"arm: no controller configuration: {exc}") from None
    return long_run_adaptation(config, options)


def long_run_adaptation(config: RMFCConfig, options: ExportOptions) -> RMFCConfig:
    """`config` with the options' vartheta leakage and omega lower bound (docs/discrete-
    rmfc.md "Long runs"); unchanged at their defaults. The bound must stay inside
    (eps_theta, omega_max) per joint: one message naming --omega-min otherwise."""
    ad = config.adaptation
    changes: dict[str, object] = {}
    if options.vartheta_leak != ad.vartheta_leak:
        changes["vartheta_leak"] = float(options.vartheta_leak)
    if options.omega_min is not None:
        low = tuple(float(v) for v in options.omega_min)
        if len(low) != config.n or not all(
                ad.eps_theta < w < hi for w, hi in zip(low, ad.omega_max, strict=True)):
            raise ExportOptionsError(
                f"--omega-min: {list(low)} must be {config.n} numbers, each in (eps_theta, "
                f"omega_max) = ({ad.eps_theta:g}, {list(ad.omega_max)}) per joint")
        changes["omega_min"] = low
    if not changes:
        return config
    return dataclasses.replace(config, adaptation=dataclasses.replace(ad, **changes))


def make_theta0(arm: object, config: RMFCConfig, options: ExportOptions) -> np.ndarray:
    """theta0 of the package: random from the seed, or the nominal-model least squares
    (initialise.nominal_theta0) with the arm file's own dynamics as the nominal model."""
    if options.theta0 == "random":
        return random_theta0(config, options.seed)
    theta0, _ = nominal_theta0(config, derive_dynamics(arm), seed=options.seed)
    return np.asarray(theta0, dtype=float)


def parameter_box(config: RMFCConfig) -> tuple[float, ...]:
    """(beta_max_i, omega_min_i, omega_max_i) of each joint, the box NAME_init checks."""
    ad = config.adaptation
    rows = zip(ad.beta_max, ad.omega_min, ad.omega_max, strict=True)
    return tuple(float(v) for row in rows for v in row)


def gate_limits(arm: object, config: RMFCConfig, options: ExportOptions) -> Limits:
    """The plausibility gate's bounds: `limits.default_limits` from the arm's joint ranges
    (`design.arm_ranges`), the reference and Ts, with the options' overrides."""
    defaults = default_limits(arm_joint_ranges(arm), config.reference, float(options.sample_time))
    return apply_overrides(defaults, {name: getattr(options, name) for name in LIMIT_FIELDS})


def effort_limits(arm: object, options: ExportOptions) -> tuple[float, ...] | None:
    """The limits the step clamps tau to: `options.effort`, else the arm's `effort` fields
    when every joint has one; None when `effort_clamp` is off or no limit is known. An
    ExportOptionsError names --effort when its count is not the arm's joint count."""
    if not options.effort_clamp:
        return None
    if options.effort is not None:
        if len(options.effort) != arm.n:
            raise ExportOptionsError(f"--effort: {len(options.effort)} limits, the arm has "
                                     f"{arm.n} joints")
        return tuple(float(v) for v in options.effort)
    limits = [getattr(link, "effort", None) for link in arm.links]
    return None if any(v is None for v in limits) else tuple(float(v) for v in limits)


def step_coupling(arm: object, controller: object, options: ExportOptions) -> float:
    """rho of the implicit step (`discrete.design_coupling` of the arm's own model, the
    design model, along the controller's reference) times `discrete.lag_factor` of the
    declared delay, velocity filter and sliding time; 1 for the explicit step (unused)."""
    if options.discretisation != "implicit":
        return 1.0
    ts = float(options.sample_time)
    try:
        rho = discrete.design_coupling(controller, derive_dynamics(arm).H)
    except np.linalg.LinAlgError as exc:  # H^-1 is the coupling's G: one message, exit 2
        raise ExportOptionsError(f"arm: the mass matrix is singular along the reference "
                                 f"path ({exc}), so the implicit step has no coupling; "
                                 "--discretisation explicit needs none") from None
    return rho * discrete.lag_factor(options.delay, float(options.velocity_filter) / ts,
                                     discrete.sliding_samples(float(options.sliding_time), ts))


def options_digest(arm: object, config: RMFCConfig, options: ExportOptions,
                   constants: dict[str, object] | None = None) -> str:
    """sha256 of the arm, the configuration, the options and the step's export-time
    `constants` (the implicit step's coupling and disturbance gain, the effort limits;
    canonical JSON)."""
    data = {"arm": arm_to_mapping(arm), "config": asdict(config), "options": asdict(options)}
    if constants:
        data["constants"] = constants
    text = json.dumps(data, sort_keys=True, separators=(",", ":"), default=repr)
    return hashlib.sha256(text.encode()).hexdigest()


def export_command(arm_name: str, options: ExportOptions) -> str:
    """The command line that regenerates the package (the arm's file name, no host path)."""
    gate = "".join(
        f" --{name.replace('_', '-')} " + " ".join(repr(float(v)) for v in getattr(options, name))
        for name in LIMIT_FIELDS
        if getattr(options, name) is not None
    )
    devices = ""
    if options.effort is not None:
        devices += " --effort " + " ".join(repr(float(v)) for v in options.effort)
    if not options.effort_clamp:
        devices += " --no-effort-clamp"
    if options.delay:
        devices += f" --delay {options.delay}"
    if options.velocity_filter:
        devices += f" --velocity-filter {float(options.velocity_filter)!r}"
    if options.vartheta_leak:
        devices += f" --vartheta-leak {float(options.vartheta_leak)!r}"
    if options.omega_min is not None:
        devices += " --omega-min " + " ".join(repr(float(v)) for v in options.omega_min)
    return (
        f"rmfc export-c {arm_name} --out DIR --precision {options.precision} "
        f"--sample-time {options.sample_time!r} --prefix {options.prefix} "
        f"--rule-base {options.rule_base} --seed {options.seed} --theta0 {options.theta0} "
        f"--discretisation {options.discretisation}" + gate + devices
    )


def package_data(arm: object, arm_name: str, options: ExportOptions,
                 theta0: np.ndarray | None = None) -> PackageData:
    """Build the controller, its sampled step and the reduced CasADi kernel. `theta0`: the
    caller's own `make_theta0(arm, config_for(arm, options), options)`, when it already
    has it (the sampled loop does), so that the nominal fit is not solved twice."""
    validate_options(options)
    config = config_for(arm, options)
    controller = build_controller(config)
    theta0 = make_theta0(arm, config, options) if theta0 is None else theta0
    mu_floor = MU_FLOOR[options.precision]
    effort = effort_limits(arm, options)
    coupling = step_coupling(arm, controller, options)
    gain = discrete.DISTURBANCE_GAIN if options.discretisation == "implicit" else 0.0
    embedded = embedded_step(controller, float(options.sample_time), mu_floor,
                             options.discretisation,
                             None if effort is None else np.asarray(effort), coupling,
                             discrete.DISTURBANCE_GAIN)
    step = embedded.function
    constants = {"discretisation": options.discretisation, "coupling": coupling,
                 "disturbance_gain": gain, "effort": effort}
    code, kernel, sz_w = casadi_kernel(step)
    if options.precision == "float":
        code = to_single_precision(code)
    data = PackageData(
        options=options,
        n=controller.n,
        rules=controller.rules,
        n_theta=controller.n * controller.n_theta,
        n_z=state_size(controller, options.discretisation),
        sz_arg=int(step.sz_arg()),
        sz_res=int(step.sz_res()),
        sz_iw=int(step.sz_iw()),
        sz_w=sz_w,
        kernel_code=code,
        kernel_name=kernel,
        segments=embedded.segments,
        theta0=tuple(float(v) for v in theta0),
        vartheta0=tuple(float(v) for v in config.adaptation.vartheta0),
        q0=tuple(float(v) for v in config.reference.q0),
        qd0=tuple(float(v) for v in config.reference.qd0),
        box=parameter_box(config),
        mu_floor=mu_floor,
        limits=gate_limits(arm, config, options),
        phase_steps=phase_increments(config.reference, float(options.sample_time)),
        periods=reference_periods(config.reference),
        digest=options_digest(arm, config, options, constants),
        command=export_command(arm_name, options),
        discretisation=options.discretisation,
        coupling=coupling,
        disturbance_gain=gain,
        effort=effort,
        saturation=embedded.saturation,
    )
    return dataclasses.replace(data, resources=measure_resources(data, step))


def measure_resources(data: PackageData, step: object) -> Resources:
    """The package's own figures (`resources`): state size exactly, time from the step's
    operation count, and (with arm-none-eabi-gcc) Cortex-M4 text and stack, measured on the
    package rendered without them (the figures are comments and unused macros)."""
    real = 4 if data.real == "float" else 8
    counts = operation_counts(step)
    lp64 = state_bytes(real, data.n_z, data.sz_w, data.sz_iw, 8, data.n)
    host_us, m4_cycles = time_estimates(counts, data.real, lp64)
    return Resources(
        state_bytes_ilp32=state_bytes(real, data.n_z, data.sz_w, data.sz_iw, 4, data.n),
        state_bytes_lp64=lp64,
        operations=tuple(counts.items()),
        host_us=host_us,
        m4_cycles=m4_cycles,
        cross=cross_figures(render_package(data), data.options.prefix),
    )


@dataclass(frozen=True)
class ExportReport:
    """An export's files (name -> text), its figures and its warnings (not errors: the
    package is written either way; `resources.budget_warnings`)."""

    files: dict[str, str]
    resources: Resources
    warnings: tuple[str, ...]


def export_package(arm: object, arm_name: str, options: ExportOptions,
                   theta0: np.ndarray | None = None) -> dict[str, str]:
    """The exported package of `arm` as file name -> text (deterministic bytes); `theta0` as
    in `package_data`."""
    return render_package(package_data(arm, arm_name, options, theta0))


def write_package(files: dict[str, str], out: Path) -> list[Path]:
    """Write the files into `out` (created); return their paths."""
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for name, text in sorted(files.items()):
        path = out / name
        path.write_bytes(text.encode("utf-8"))
        paths.append(path)
    return paths


def resolve_arm(arm_spec: str) -> tuple[object, Path]:
    """(arm, its file) of an ARM argument: a path, or the name of a shipped arm. An
    ExportOptionsError names a missing file or the arm file's first problem."""
    path = arm_path(arm_spec)
    if not path.is_file():
        raise ExportOptionsError(f"arm: no such file or shipped arm {arm_spec!r}")
    try:
        return load_any(path), path
    except ArmError as exc:
        raise ExportOptionsError(str(exc)) from None


def export_arm(arm_spec: str, options: ExportOptions) -> dict[str, str]:
    """`rmfc export-c ARM [options]` without the printing: the options checked, the arm
    resolved (`resolve_arm`), the package as file name -> text (`write_package` writes it)."""
    return export_report(arm_spec, options).files


def export_report(
    arm_spec: str, options: ExportOptions, max_state_bytes: int = DEFAULT_MAX_STATE_BYTES
) -> ExportReport:
    """`export_arm` with the package's figures and warnings: the estimated step longer than
    the sample period, or NAME_state above `max_state_bytes` (`--max-state-bytes`)."""
    validate_options(options)
    if isinstance(max_state_bytes, bool) or not isinstance(max_state_bytes, int) or (
        max_state_bytes <= 0
    ):
        raise ExportOptionsError(
            f"--max-state-bytes: {max_state_bytes!r} must be a positive integer"
        )
    arm, path = resolve_arm(arm_spec)
    data = package_data(arm, path.name, options)
    warnings = budget_warnings(data.resources, float(options.sample_time), max_state_bytes)
    return ExportReport(render_package(data), data.resources, tuple(warnings))
