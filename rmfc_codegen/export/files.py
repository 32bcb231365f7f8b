"""The six files of an exported package, rendered from the Jinja2 templates in
`rmfc_codegen/export/templates/` (NAME.h, NAME.c, example_main.c, Makefile, CMakeLists.txt,
README.md).

Owns no equation. `PackageData` holds what the templates need (sizes, names, the reduced
kernel, the embedded constants); `template_values` turns it into the values the templates
print (literals in the package's precision, status lines, byte counts); the templates hold
every line of text. The output is deterministic, byte for byte (tests/test_export.py
compares it with the committed `generated/`).
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import jinja2

from rmfc_codegen import __version__
from rmfc_codegen.export.ctext import c_array, c_literal
from rmfc_codegen.export.limits import JUMP_MARGIN, Q_LIMIT_MARGIN, QD_LIMIT_FACTOR, Limits
from rmfc_codegen.export.options import SATURATED_FLAG, STATUS_CODES, ExportOptions
from rmfc_codegen.export.resources import M4_CLOCK_HZ, M4_FLAGS, Resources
from rmfc_codegen.export.resources import state_bytes as layout_bytes

EXAMPLE_STEPS = 200  # samples of the example's fixed input sequence

# Template -> file name of the package ({p}: the prefix), in the order of the package.
TEMPLATES = {
    "header.h.j2": "{p}.h",
    "source.c.j2": "{p}.c",
    "example_main.c.j2": "example_main.c",
    "Makefile.j2": "Makefile",
    "CMakeLists.txt.j2": "CMakeLists.txt",
    "README.md.j2": "README.md",
}

ENVIRONMENT = jinja2.Environment(
    loader=jinja2.PackageLoader("rmfc_codegen.export", "templates"),
    keep_trailing_newline=True,
    undefined=jinja2.StrictUndefined,
    autoescape=False,
    trim_blocks=True,
    lstrip_blocks=True,
)


@dataclass(frozen=True)
class PackageData:
    """Everything the templates need, computed once (`package.package_data`)."""

    options: ExportOptions
    n: int
    rules: int
    n_theta: int
    n_z: int
    sz_arg: int
    sz_res: int
    sz_iw: int
    sz_w: int
    kernel_code: str
    kernel_name: str
    segments: tuple[tuple[int, int], ...]  # z_next slice of each kernel output after tau
    theta0: tuple[float, ...]
    vartheta0: tuple[float, ...]
    q0: tuple[float, ...]
    qd0: tuple[float, ...]
    box: tuple[float, ...]  # beta_max_i, omega_min_i, omega_max_i of each joint
    mu_floor: float  # firing strengths below it are 0 in the step (step.embedded_step)
    limits: Limits  # the plausibility gate's bounds (export.limits)
    phase_steps: tuple[int, ...]  # c_i of limits.phase_increments (float's time base)
    periods: tuple[float, ...]  # P_i = 2 pi / w_i (limits.reference_periods)
    digest: str
    command: str
    resources: Resources | None = None  # the package's figures (package.measure_resources)
    # issue 11: the step's discretisation and its export-time constants (rho of
    # `discrete.design_coupling` x `discrete.lag_factor`, lambda of the disturbance
    # estimate; 1 and 0 for the explicit step), the effort limits tau is clamped to (None:
    # no clamp) and whether the kernel returns the per-joint saturation flags
    discretisation: str = "explicit"
    coupling: float = 1.0
    disturbance_gain: float = 0.0
    effort: tuple[float, ...] | None = None
    saturation: bool = False

    @property
    def real(self) -> str:
        return self.options.precision


def real_bytes(d: PackageData) -> int:
    """sizeof(NAME_real)."""
    return 4 if d.real == "float" else 8


def state_bytes(d: PackageData, pointer_bytes: int = 4) -> int:
    """sizeof(NAME_state) with `pointer_bytes` pointers (4: Cortex-M4 / ILP32, 8: LP64)."""
    return layout_bytes(real_bytes(d), d.n_z, d.sz_w, d.sz_iw, pointer_bytes, d.n)


def resource_values(r: Resources | None, sample_time: float) -> dict[str, object]:
    """The figures of `resources` as the templates print them (None: not yet measured)."""
    if r is None:
        return {"measured": False, "cross": None}
    ops = dict(r.operations)
    return {
        "measured": True,
        "host_us": f"{r.host_us:.1f}",
        "m4_cycles": f"{r.m4_cycles:,.0f}",
        "m4_us": f"{r.m4_us:,.0f}",
        "m4_mhz": f"{M4_CLOCK_HZ / 1e6:.0f}",
        "m4_clock_for_period": f"{r.m4_cycles / sample_time / 1e6:.0f}",
        "period_text": f"{sample_time:g}",
        "ops_basic": f"{ops['basic']:,}",
        "ops_heavy": f"{ops['sqrt'] + ops['div'] + ops['call']:,}",
        "cross": r.cross,
        "m4_flags": " ".join(M4_FLAGS),
        "library_path": " -> ".join(r.cross.library_path) if r.cross else "",
    }


def template_values(d: PackageData) -> dict[str, object]:
    """The names the templates read: PackageData's fields, the prefix `p` and `up`, the
    versions, and every constant already written as a C literal of the precision."""
    p, prec = d.options.prefix, d.real
    return {
        "p": p,
        "up": p.upper(),
        "real": prec,
        "rmfc_version": __version__,
        "casadi_version": ca.__version__,
        "command": d.command,
        "digest": d.digest,
        "n": d.n,
        "rules": d.rules,
        "rule_base": d.options.rule_base,
        "n_theta": d.n_theta,
        "n_z": d.n_z,
        "sample_time": c_literal(float(d.options.sample_time), prec),
        "mu_floor": c_literal(d.mu_floor, prec),
        "theta0_box": [c_literal(v, prec) for v in d.box],
        "limits": {
            name: [c_literal(v, prec) for v in getattr(d.limits, name)]
            for name in ("q_min", "q_max", "qd_max", "dq_max")
        },
        "limits_text": {
            name: ", ".join(f"{v:.6g}" for v in getattr(d.limits, name))
            for name in ("q_min", "q_max", "qd_max", "dq_max")
        },
        "q_margin_pct": f"{100 * Q_LIMIT_MARGIN:g}",
        "qd_factor": f"{QD_LIMIT_FACTOR:g}",
        "jump_margin": f"{JUMP_MARGIN:g}",
        "phase_steps": [f"{c}ULL" for c in d.phase_steps],
        "periods": [c_literal(v, prec) for v in d.periods],
        "two_m24": c_literal(2.0**-24, prec),
        "two_m48": c_literal(2.0**-48, prec),
        "bits_type": "unsigned int" if prec == "float" else "unsigned long long",
        "exponent_mask": "0x7F800000U" if prec == "float" else "0x7FF0000000000000ULL",
        "sz_arg": d.sz_arg,
        "sz_res": d.sz_res,
        "sz_iw": d.sz_iw,
        "sz_w": d.sz_w,
        "kernel_code": d.kernel_code,
        "kernel_name": d.kernel_name,
        "segments": d.segments,
        "statuses": [
            {"name": name, "code": code, "text": text.replace("NAME_", p + "_")}
            for name, code, text in (*STATUS_CODES, SATURATED_FLAG)
        ],
        "discretisation": d.discretisation,
        "implicit": d.discretisation == "implicit",
        "coupling": c_literal(d.coupling, prec),
        "coupling_text": f"{d.coupling:.6g}",
        "disturbance_gain": c_literal(d.disturbance_gain, prec),
        "effort": None if d.effort is None else [c_literal(v, prec) for v in d.effort],
        "effort_text": "" if d.effort is None else ", ".join(f"{v:.6g}" for v in d.effort),
        "saturation": d.saturation,
        "saturated_flag": SATURATED_FLAG[1],
        "memory_start": 3 * d.n + d.n_theta,
        "theta0_text": d.options.theta0_text,
        "theta0_table": c_array(d.theta0, prec),
        "vartheta0": [c_literal(v, prec) for v in d.vartheta0],
        "q0": [c_literal(v, prec) for v in d.q0],
        "qd0": [c_literal(v, prec) for v in d.qd0],
        "state_bytes": state_bytes(d),
        "state_bytes_lp64": state_bytes(d, 8),
        **resource_values(d.resources, float(d.options.sample_time)),
        "theta0_bytes": real_bytes(d) * d.n_theta,
        "example_steps": EXAMPLE_STEPS,
    }


def render_package(d: PackageData) -> dict[str, str]:
    """File name -> contents of the whole package."""
    values = template_values(d)
    return {
        name.format(p=d.options.prefix): ENVIRONMENT.get_template(template).render(values)
        for template, name in TEMPLATES.items()
    }
