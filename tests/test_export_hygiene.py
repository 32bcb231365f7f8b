"""Hygiene of the exported package (issue 18): names that cannot collide, builds that give
the same bits, float constants only, a theta0 checked against the box, no subnormals.

Each test checks a property against an independent view (the rendered files, the compiled
objects, the running package), not against the lists of `export.names`.
"""

from __future__ import annotations

import dataclasses
import json
import re
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import derive
from rmfc_codegen import export
from rmfc_codegen.cli import main
from rmfc_codegen.errors import ExportOptionsError
from rmfc_codegen.export import ExportOptions, HostController
from rmfc_codegen.export.names import package_identifiers
from rmfc_codegen.export.package import package_data
from tests.test_export import M4_FLAGS, PREFIX, need, sh

# Headers a C or POSIX program commonly includes, and targets Make / CMake own (written
# out here, not taken from export.names).
HEADERS = ["math", "stdio", "stdlib", "string", "features", "time", "unistd", "pthread", "Math"]
TARGETS = ["all", "clean", "install", "test", "help", "ALL_BUILD", "ZERO_CHECK", "package"]
MEMBERS = {"z_next", "vartheta_init", "qM_init", "qdM_init", "q_min", "q_max", "qd_max", "dq_max",
           "q_last", "has_last"}  # struct members: own namespace
REFUSED = ["example_main", "example", *HEADERS, *TARGETS, "a" * 31, "a" * 26, "isqrt", "strx"]


@pytest.fixture(scope="module")
def paper_data():
    """PackageData of the paper arm in float (rendered again under other prefixes)."""
    return package_data(derive.paper_arm(), "paper_2link.toml", ExportOptions(precision="float"))


@pytest.mark.parametrize("prefix", REFUSED)
def test_colliding_prefixes_are_refused(prefix, tmp_path, capsys):
    with pytest.raises(ExportOptionsError, match="--prefix"):
        export.validate_prefix(prefix)
    assert main(["export-c", "paper_2link", "--out", str(tmp_path / "o"), "--prefix", prefix]) == 2
    err = capsys.readouterr().err.strip()
    assert "--prefix" in err and len(err.splitlines()) == 1


@settings(max_examples=60, deadline=None)
@given(st.from_regex(r"[A-Za-z][A-Za-z0-9_]{0,30}", fullmatch=True))
def test_accepted_prefixes_cannot_collide(paper_data, prefix):
    try:
        export.validate_prefix(prefix)
    except ExportOptionsError:
        return
    options = dataclasses.replace(paper_data.options, prefix=prefix)
    files = export.render_package(dataclasses.replace(paper_data, options=options))
    products = [f"{prefix}.o", f"lib{prefix}.a", "example", "example_main.o", prefix,
                f"{prefix}_example"]
    names = [n.lower() for n in [*files, *products]]
    assert len(set(names)) == len(names), names
    assert prefix.lower() not in {h.lower() for h in HEADERS} | {t.lower() for t in TARGETS}
    text = files[f"{prefix}.h"] + files[f"{prefix}.c"]
    found = set(re.findall(rf"\b(?:{prefix}|{prefix.upper()})_\w+", text)) - MEMBERS
    declared = set(package_identifiers(prefix))
    assert found <= declared, sorted(found - declared)
    header = set(re.findall(rf"\b(?:{prefix}|{prefix.upper()})_\w+", files[f"{prefix}.h"]))
    header -= MEMBERS
    assert len({name[:31] for name in header}) == len(header)


# --- item 3: every constant of the float package is a float ----------------------------------

DOUBLE_LITERAL = re.compile(r"(?<![\w.])(\d+\.\d*|\.\d+|\d+(?=[eE]))([eE][-+]?\d+)?(?![fF\w])")


def test_float_package_has_only_float_constants(paper_data, tmp_path):
    files = export.render_package(paper_data)
    for name in ("rmfc.h", "rmfc.c", "example_main.c"):
        code = re.sub(r"/\*.*?\*/|\"[^\"]*\"", " ", files[name], flags=re.S)
        assert not DOUBLE_LITERAL.findall(code), (name, DOUBLE_LITERAL.findall(code)[:5])
        allowed = code.count("(double)tau[i]")
        assert len(re.findall(r"\bdouble\b", code)) == allowed, name
    export.write_package(files, tmp_path)
    gcc = need("arm-none-eabi-gcc")
    for src in ("rmfc.c", "example_main.c"):
        sh(gcc, "-std=c99", "-Wall", "-Wextra", "-Wdouble-promotion", "-Werror", *M4_FLAGS,
           "-c", src, "-o", src + ".o", cwd=tmp_path)


# --- item 2: the package's own builds keep the bits ----------------------------------------


def _fma_count(objdump: str, obj: Path) -> int:
    text = sh(objdump, "-d", str(obj))
    return len(re.findall(r"\bv(fma|fms|fnma|fnms)\.", text))


def test_package_builds_do_not_contract(paper_data, tmp_path):
    """The float package for the Cortex-M4 with arm-none-eabi-gcc through its Makefile and
    through its CMakeLists.txt: no fused multiply-add (gnu99 gave 104), strict C99."""
    gcc, objdump, cmake, make = (
        need(t) for t in ("arm-none-eabi-gcc", "arm-none-eabi-objdump", "cmake", "make")
    )
    files = export.render_package(paper_data)
    export.write_package(files, tmp_path)
    m4 = " ".join(M4_FLAGS)
    sh(make, "-C", str(tmp_path), f"CC={gcc}", f"CFLAGS={m4}", "rmfc.o")
    assert _fma_count(objdump, tmp_path / "rmfc.o") == 0
    build = tmp_path / "cmake-m4"
    sh(cmake, "-S", str(tmp_path), "-B", str(build), f"-DCMAKE_C_COMPILER={gcc}",
       "-DCMAKE_SYSTEM_NAME=Generic", f"-DCMAKE_C_FLAGS={m4}",
       "-DCMAKE_TRY_COMPILE_TARGET_TYPE=STATIC_LIBRARY", "-DCMAKE_EXPORT_COMPILE_COMMANDS=ON")
    sh(cmake, "--build", str(build), "--target", "rmfc")
    (command,) = [c["command"] for c in json.loads((build / "compile_commands.json").read_text())
                  if c["file"].endswith("rmfc.c")]
    assert "-std=c99" in command and "-ffp-contract=off" in command, command
    (obj,) = [p for p in build.rglob("rmfc.c.o*") if p.suffix in (".o", ".obj")]
    assert _fma_count(objdump, obj) == 0
    # Control: the same source in gnu99 does contract, so the count above can see it.
    sh(gcc, "-std=gnu99", *M4_FLAGS, "-c", "rmfc.c", "-o", "gnu.o", cwd=tmp_path)
    assert _fma_count(objdump, tmp_path / "gnu.o") > 0


def test_qemu_arm_makefile_build_matches_host_bits(paper_data, tmp_path):
    """The example built by the package's Makefile on the host and for ARM (qemu-arm)
    prints the same torques, bit for bit (%.17g of every float)."""
    gcc, cross, qemu, make = (need(t) for t in ("gcc", "arm-linux-gnueabihf-gcc", "qemu-arm",
                                                "make"))
    host_dir, arm_dir = tmp_path / "host", tmp_path / "arm"
    files = export.render_package(paper_data)
    for d in (host_dir, arm_dir):
        export.write_package(files, d)
    sh(make, "-C", str(host_dir), f"CC={gcc}", "example")
    sh(make, "-C", str(arm_dir), f"CC={cross}", "LDFLAGS=-static", "example")
    assert sh(qemu, str(arm_dir / "example")) == sh(str(host_dir / "example"))


# --- item 4: init checks theta0 against the box --------------------------------------------


@pytest.mark.parametrize("precision", ["double", "float"])
@pytest.mark.parametrize("entry, value", [("omega", 0.0), ("omega", -1.0), ("omega", 1e9),
                                           ("beta", 1e9), ("beta", -1e9), ("omega_last", 0.0)])
def test_init_refuses_theta0_outside_the_box(precision, entry, value):
    files = export.generated_files()[f"rmfc_paper_{precision}"]
    ctl = HostController(files, PREFIX)
    ffi, lib = ctl.ffi, ctl.lib
    n_theta = int(lib.RMFC_PAPER_N_THETA)
    rules = (n_theta // 2 - 1) // 2  # n = 2 joints of 2N + 1 entries
    default = lib.rmfc_paper_default_params
    theta = ffi.new("rmfc_paper_real[]", n_theta)
    for i in range(n_theta):
        theta[i] = default.theta0[i]
    index = {"beta": 3, "omega": rules + 7, "omega_last": 2 * rules}[entry] + n_theta // 2
    theta[index] = value
    params = ffi.new("rmfc_paper_params *")  # the defaults' initial values, our theta0
    ffi.memmove(params, ffi.addressof(default), ffi.sizeof("rmfc_paper_params"))
    params.theta0 = theta
    before = ctl.state_bytes()
    assert ctl.init(params) == int(lib.RMFC_PAPER_ERR_ARGUMENT)
    assert ctl.state_bytes() == before
    theta[index] = default.theta0[index]
    assert ctl.init(params) == int(lib.RMFC_PAPER_OK)
