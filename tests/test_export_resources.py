"""What a package states about its cost (issue 18, items 5 and 6): the state size it states
is sizeof(NAME_state) on the host and on the Cortex-M4, the export warns when the state is
too large or the step too slow, and the float step computes no subnormal number.

No test is timed: the speed itself is measured by benchmarks/export_step.py. The subnormal
test reads the x86 MXCSR flags (denormal operand, underflow) around each step instead.
"""

from __future__ import annotations

import os
import platform
import re

import casadi as ca
import numpy as np
import pytest

import derive
from rmfc_codegen import export
from rmfc_codegen.build import build_controller
from rmfc_codegen.cli import main
from rmfc_codegen.design import defaults, reference
from rmfc_codegen.export import ExportOptions, HostController
from rmfc_codegen.export.step import MU_FLOOR, embedded_step, initial_z
from rmfc_codegen.initialise import random_theta0
from tests.test_export import M4_FLAGS, PREFIX, need, sh

FAR = [(2.9, -2.9, 2.9, -2.9), (-3.0, 3.0, 3.0, 3.0), (2.5, 2.5, -2.5, 2.5)]
# s between the design's path samples in the fast three-joint test: 10 times PATH_STEP, so
# 201 samples still span the whole PATH_HORIZON
COARSE_PATH_STEP = 10 * reference.PATH_STEP


def _coarse_path(ref, horizon: float = reference.PATH_HORIZON,
                 step: float = COARSE_PATH_STEP) -> reference.ReferencePath:
    return reference.reference_path(ref, horizon, step)


FLAGS_MAIN = r"""
#include <stdio.h>
#include <stdlib.h>
#include <xmmintrin.h>
#include "PREFIX.h"
static PREFIX_state s;
int main(int argc, char **argv)
{
    int k, flagged = 0;
    PREFIX_real q[2], qd[2], tau[2];
    PREFIX_limits wide = PREFIX_export_limits; /* the gate open: the far states reach the step */
    q[0] = (PREFIX_real)atof(argv[1]); q[1] = (PREFIX_real)atof(argv[2]);
    qd[0] = (PREFIX_real)atof(argv[3]); qd[1] = (PREFIX_real)atof(argv[4]);
    PREFIX_init(&s, 0);
    for (k = 0; k < 2; ++k) {
        wide.q_min[k] = -1e30f, wide.q_max[k] = 1e30f, wide.qd_max[k] = 1e30f;
        wide.dq_max[k] = 1e30f;
    }
    if (PREFIX_set_limits(&s, &wide) != 0) return 1;
    for (k = 0; k < 50; ++k) {
        _mm_setcsr(_mm_getcsr() & ~0x3Fu);
        if (PREFIX_step(&s, q, qd, tau) != 0) return 2;
        flagged += (_mm_getcsr() & 0x12u) != 0; /* DE: denormal operand, UE: underflow */
    }
    printf("%d\n", flagged);
    return 0;
}
"""


@pytest.fixture(scope="module")
def paper_files():
    """The paper packages, precision -> files."""
    return {
        precision: export.export_package(
            derive.paper_arm(), export.PAPER_ARM_NAME, ExportOptions(PREFIX, precision)
        )
        for precision in export.PRECISIONS
    }


@pytest.mark.skipif(platform.machine() not in ("x86_64", "AMD64"), reason="reads x86 MXCSR")
def test_float_step_computes_no_subnormal(paper_files, tmp_path):
    gcc = need("gcc")
    export.write_package(paper_files["float"], tmp_path)
    (tmp_path / "flags.c").write_text(FLAGS_MAIN.replace("PREFIX", PREFIX))
    sh(gcc, "-O2", "-std=c99", "-ffp-contract=off", "-o", "flags", "flags.c", f"{PREFIX}.c",
       "-lm", cwd=tmp_path)
    rng = np.random.default_rng(18)
    states = FAR + [tuple(rng.uniform(-10, 10, 4)) for _ in range(12)]
    for x in states:
        out = sh(str(tmp_path / "flags"), *(f"{v:.6f}" for v in x), cwd=tmp_path)
        assert out.split()[0] == "0", f"subnormal operation in the float step at x = {x}"


def test_floored_step_agrees_far_from_the_rules(paper_files):
    """The C float step and its CasADi form (floor and exponent clamp included) agree at
    states where most firing strengths are floored."""
    options = ExportOptions(PREFIX, "float")
    config = export.config_for(derive.paper_arm(), options)
    controller = build_controller(config)
    step = embedded_step(controller, export.DEFAULT_SAMPLE_TIME, MU_FLOOR["float"]).function
    theta0 = random_theta0(config, options.seed)
    ctl = HostController(paper_files["float"], PREFIX)
    for x in FAR:
        ctl.init()
        status, tau = ctl.step(0.0, x[:2], x[2:])
        expected = np.asarray(step(initial_z(controller, theta0), ca.DM(x), 0.0, theta0)[0])
        assert status == 0
        np.testing.assert_allclose(tau, expected.ravel(), rtol=1e-4, atol=1e-4)


def _stated(header: str, macro: str) -> int:
    return int(re.search(rf"#define {PREFIX.upper()}_{macro} (\d+)", header).group(1))


@pytest.mark.parametrize("precision", export.PRECISIONS)
def test_stated_state_size_is_sizeof(paper_files, precision, tmp_path):
    files = paper_files[precision]
    header = files[f"{PREFIX}.h"]
    lp64 = int(re.search(r"Cortex-M4\); (\d+) on LP64", header).group(1))
    ctl = HostController(files, PREFIX)
    assert ctl.ffi.sizeof(f"{PREFIX}_state") == (lp64 if ctl.ffi.sizeof("void *") == 8 else
                                                  _stated(header, "STATE_BYTES"))
    gcc = need("arm-none-eabi-gcc")
    export.write_package(files, tmp_path)
    (tmp_path / "size.c").write_text(
        f'#include "{PREFIX}.h"\n_Static_assert(sizeof({PREFIX}_state) == '
        f'{PREFIX.upper()}_STATE_BYTES, "stated size");\n'
    )
    sh(gcc, "-std=c11", *M4_FLAGS, "-c", "size.c", "-o", "size.o", cwd=tmp_path)


@pytest.mark.parametrize("precision", export.PRECISIONS)
def test_stated_stack_covers_the_step_frame(paper_files, precision, tmp_path):
    """NAME_STACK_BYTES is at least NAME_step's own frame (-fstack-usage) plus a libm call."""
    gcc = need("arm-none-eabi-gcc")
    files = paper_files[precision]
    export.write_package(files, tmp_path)
    sh(gcc, "-std=c99", *M4_FLAGS, "-fstack-usage", "-c", f"{PREFIX}.c", "-o", "k.o",
       cwd=tmp_path)
    frame = int(re.search(rf":{PREFIX}_step\t(\d+)", (tmp_path / "k.su").read_text()).group(1))
    assert _stated(files[f"{PREFIX}.h"], "STACK_BYTES") > frame


def test_paper_packages_do_not_warn():
    for precision in export.PRECISIONS:
        data = export.package_data(
            derive.paper_arm(), export.PAPER_ARM_NAME, ExportOptions(PREFIX, precision)
        )
        assert export.budget_warnings(data.resources, 1e-3, export.DEFAULT_MAX_STATE_BYTES) == []


def _check_three_joint_grid_warns(report: export.ExportReport) -> None:
    assert report.resources.state_bytes_ilp32 > 10**6
    assert any("--max-state-bytes 65536" in w for w in report.warnings)
    slow = export.budget_warnings(report.resources, 1e-4, 2 * 10**6)
    assert len(slow) == 1 and "longer than the sample period" in slow[0]


def test_three_joint_grid_warns(monkeypatch):
    """planar_3link's grid (15 625 rules per joint) with the design's reference path sampled
    COARSE_PATH_STEP apart: the path sets the open parameters' values, not the package's
    sizes or operations, which are what the warnings are about (3 x 15 625 firing strengths
    at each of the full path's 2 001 samples take 3/4 of the full export's 30 s)."""
    monkeypatch.setattr(defaults, "reference_path", _coarse_path)
    _check_three_joint_grid_warns(export.export_report("planar_3link",
                                                       ExportOptions(rule_base="grid")))


@pytest.mark.skipif(not os.environ.get("RMFC_LONG_RUN"), reason="set RMFC_LONG_RUN=1: the "
                    "export at the design's full path (about 30 s)")
def test_three_joint_grid_warns_with_the_full_design_path():
    _check_three_joint_grid_warns(export.export_report("planar_3link",
                                                       ExportOptions(rule_base="grid")))


def test_cli_prints_the_warning(tmp_path, capsys):
    args = ["export-c", "paper_2link", "--out", str(tmp_path / "o"), "--max-state-bytes", "1000"]
    assert main(args) == 0
    assert "warning: NAME_state is" in capsys.readouterr().err
