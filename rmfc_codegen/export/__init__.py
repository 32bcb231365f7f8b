"""Embedded C export of the RMFC (`rmfc export-c`, issue 4): a self-contained C99 package
with no malloc, no mutable globals and nothing from libc beyond <math.h>.

Once per sample period Ts the caller passes the measurement (qbar, qdbar); `NAME_step`
returns the torque for the period (its robust term implicit or explicit, clamped to the
effort limits where given, issue 11) and advances the controller's own state
z = [qM; qdM; theta; vartheta] (implicit: and delta, s^) and its sample counter k (the time
t = k Ts) by one period;
what it promises for any input (box, plausibility gate, NaN under -ffast-math, aliasing,
time) is docs/export.md's contract (issue 16). The subpackage, in the order
the data flows:

- `options`: `ExportOptions`, their bounds (`validate_options`, `ExportOptionsError`), the
  command line's defaults, the status codes of the C API, the names a prefix may not take.
- `step`: the mathematics of one period (eqs. 3, 15, 24-28 with zero-order hold: RK4 for
  the reference model, forward Euler for the adaptation), built from `rmfc_codegen.build`'s
  laws: `sampled_step` (the reference) and `embedded_step` (what the C is generated from,
  same bits, laid out for a small work array).
- `limits`: the plausibility gate's default bounds and the float package's integer time
  base (`default_limits`, `phase_increments`, `reduced_time`).
- `ctext`: C text transformations: the tokeniser, top-level items, CasADi kernel fix-ups,
  single precision (`to_single_precision`), C literals and static tables.
- `packing`: the kernel's work slots placed first-fit by live range (`pack_work`).
- `kernel`: CasADi's C of the step reduced to one static kernel (`casadi_kernel`).
- `files` + `templates/*.j2`: the six files (NAME.h, NAME.c, example_main.c, Makefile,
  CMakeLists.txt, README.md), rendered by Jinja2 from `PackageData`.
- `package`: arm + options -> files (`export_package`, `export_arm`, `write_package`):
  configuration, theta0, digest and command line of the package.
- `golden`: the committed `generated/` packages of the paper arm (`update_generated`;
  `python -m rmfc_codegen.export --update-generated`).
- `resources`: what a step costs (state size, Cortex-M4 stack and text, time estimates)
  and the export's warnings (`budget_warnings`).
- `host`: a package compiled for this machine and called through cffi (`HostController`).
"""

from rmfc_codegen.discrete import DEFAULT_DISCRETISATION, DISCRETISATIONS
from rmfc_codegen.errors import ExportOptionsError
from rmfc_codegen.export.ctext import (
    ExportError,
    Token,
    TopItem,
    c_array,
    c_literal,
    is_floating_literal,
    reachable_items,
    render,
    split_top_level,
    to_single_precision,
    tokenize,
)
from rmfc_codegen.export.files import EXAMPLE_STEPS, PackageData, render_package, state_bytes
from rmfc_codegen.export.golden import (
    GENERATED_DIR,
    PAPER_ARM_NAME,
    generated_files,
    paper_packages,
    update_generated,
)
from rmfc_codegen.export.host import HostController, HostSource, StepFn, host_source
from rmfc_codegen.export.kernel import casadi_kernel
from rmfc_codegen.export.options import (
    C_KEYWORDS,
    DEFAULT_PREFIX,
    DEFAULT_SAMPLE_TIME,
    DEFAULT_SEED,
    DOUBLE_MATH,
    MAX_PREFIX_LENGTH,
    PRECISIONS,
    SATURATED_FLAG,
    STATUS_CODES,
    THETA0_SOURCES,
    ExportOptions,
    validate_options,
    validate_prefix,
)
from rmfc_codegen.export.package import (
    ExportReport,
    config_for,
    effort_limits,
    export_arm,
    export_command,
    export_package,
    export_report,
    is_paper_arm,
    make_theta0,
    options_digest,
    package_data,
    resolve_arm,
    step_coupling,
    write_package,
)
from rmfc_codegen.export.packing import pack_work
from rmfc_codegen.export.resources import (
    DEFAULT_MAX_STATE_BYTES,
    CrossFigures,
    Resources,
    budget_warnings,
    cross_figures,
)
from rmfc_codegen.export.step import (
    EmbeddedStep,
    embedded_step,
    initial_z,
    rk4_reference,
    sampled_step,
    state_size,
)

__all__ = [
    "C_KEYWORDS",
    "DEFAULT_DISCRETISATION",
    "DEFAULT_MAX_STATE_BYTES",
    "DEFAULT_PREFIX",
    "DEFAULT_SAMPLE_TIME",
    "DEFAULT_SEED",
    "DISCRETISATIONS",
    "DOUBLE_MATH",
    "EXAMPLE_STEPS",
    "GENERATED_DIR",
    "MAX_PREFIX_LENGTH",
    "PAPER_ARM_NAME",
    "PRECISIONS",
    "SATURATED_FLAG",
    "STATUS_CODES",
    "THETA0_SOURCES",
    "CrossFigures",
    "EmbeddedStep",
    "ExportError",
    "ExportOptions",
    "ExportOptionsError",
    "ExportReport",
    "HostController",
    "HostSource",
    "PackageData",
    "Resources",
    "StepFn",
    "Token",
    "TopItem",
    "budget_warnings",
    "c_array",
    "c_literal",
    "casadi_kernel",
    "config_for",
    "cross_figures",
    "effort_limits",
    "embedded_step",
    "export_arm",
    "export_command",
    "export_package",
    "export_report",
    "generated_files",
    "host_source",
    "initial_z",
    "is_floating_literal",
    "is_paper_arm",
    "make_theta0",
    "options_digest",
    "pack_work",
    "package_data",
    "paper_packages",
    "reachable_items",
    "render",
    "render_package",
    "resolve_arm",
    "rk4_reference",
    "sampled_step",
    "split_top_level",
    "state_bytes",
    "state_size",
    "step_coupling",
    "to_single_precision",
    "tokenize",
    "update_generated",
    "validate_options",
    "validate_prefix",
    "write_package",
]
