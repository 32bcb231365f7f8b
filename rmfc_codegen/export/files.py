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
from rmfc_codegen.export.options import STATUS_CODES, ExportOptions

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
    digest: str
    command: str

    @property
    def real(self) -> str:
        return self.options.precision


def real_bytes(d: PackageData) -> int:
    """sizeof(NAME_real)."""
    return 4 if d.real == "float" else 8


def state_bytes(d: PackageData) -> int:
    """sizeof(NAME_state) on a 32-bit target (reals, int work, one pointer)."""
    return real_bytes(d) * (2 * d.n_z + d.sz_w) + 4 * d.sz_iw + 4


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
        "sample_time": repr(d.options.sample_time),
        "sz_arg": d.sz_arg,
        "sz_res": d.sz_res,
        "sz_iw": d.sz_iw,
        "sz_w": d.sz_w,
        "kernel_code": d.kernel_code,
        "kernel_name": d.kernel_name,
        "segments": d.segments,
        "statuses": [
            {"name": name, "code": code, "text": text.replace("NAME_", p + "_")}
            for name, code, text in STATUS_CODES
        ],
        "theta0_text": d.options.theta0_text,
        "theta0_table": c_array(d.theta0, prec),
        "vartheta0": [c_literal(v, prec) for v in d.vartheta0],
        "q0": [c_literal(v, prec) for v in d.q0],
        "qd0": [c_literal(v, prec) for v in d.qd0],
        "state_bytes": state_bytes(d),
        "theta0_bytes": real_bytes(d) * d.n_theta,
        "stack_pointers": d.sz_arg + d.sz_res,
        "stack_reals": 3 * d.n,
        "example_steps": EXAMPLE_STEPS,
    }


def render_package(d: PackageData) -> dict[str, str]:
    """File name -> contents of the whole package."""
    values = template_values(d)
    return {
        name.format(p=d.options.prefix): ENVIRONMENT.get_template(template).render(values)
        for template, name in TEMPLATES.items()
    }
