"""Tests of the embedded C export (`rmfc export-c`, issue 4).

Tools (gcc, cppcheck, arm-none-eabi-gcc, arm-linux-gnueabihf-gcc, qemu-arm) are installed by
.ci/run; a test that needs a missing tool skips locally and FAILS in CI (env CI set).
The golden packages under generated/ are rewritten with RMFC_UPDATE_GOLDEN=1 (or
`python -m rmfc_codegen.export --update-generated`).
"""

from __future__ import annotations

import difflib
import functools
import os
import re
import shutil
import subprocess
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

import derive
from rmfc_codegen import discrete, export
from rmfc_codegen.build import build_controller
from rmfc_codegen.cli import main
from rmfc_codegen.errors import ExportOptionsError
from rmfc_codegen.experiments.sampled_loop import (
    Devices,
    casadi_run,
    plant_integrator,
    reference_trajectory,
    run,
)
from rmfc_codegen.export import ExportOptions, HostController
from rmfc_codegen.initialise import random_theta0

PREFIX = "rmfc_paper"
# The repository's generated/ (not the installed package's location: CI installs a copy).
GENERATED = Path(__file__).resolve().parent.parent / "generated"
HORIZON = 20.0  # s of sampled-data closed loop compared against CasADi (issue 4)
TS = export.DEFAULT_SAMPLE_TIME
CFLAGS = ["-std=c99", "-Wall", "-Wextra", "-Werror", "-pedantic", "-Wdouble-promotion"]
M4_FLAGS = ["-mcpu=cortex-m4", "-mthumb", "-mfloat-abi=hard", "-mfpu=fpv4-sp-d16", "-O2"]
# GCC turns copy and fill loops into calls of these even in a freestanding build (GCC manual,
# "Standards": a freestanding environment must provide memcpy, memmove, memset, memcmp);
# -fno-tree-loop-distribute-patterns removes them, and the test checks that too.
GCC_SUPPORT = {"memcpy", "memmove", "memset", "memcmp"}
MATH = export.DOUBLE_MATH | {f + "f" for f in export.DOUBLE_MATH}
# Soft-double helpers of libgcc: the Cortex-M4 FPU is single precision, so the double
# package needs them; the float package must not.
SOFT_DOUBLE = re.compile(r"__aeabi_(d\w+|[fi]2d|d2[fi]\w*|l2d|ul2d|ui2d)$")


def need(tool: str) -> str:
    """Path of `tool`; skip if it is missing, but fail in CI, which installs it."""
    path = shutil.which(tool)
    if path is None:
        if os.environ.get("CI"):
            pytest.fail(f"{tool} is missing in CI: .ci/run must install it")
        pytest.skip(f"{tool} is not installed")
    return path


def sh(*cmd: str, cwd: Path | None = None) -> str:
    proc = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, f"{' '.join(cmd)} failed:\n{proc.stdout}\n{proc.stderr}"
    return proc.stdout + proc.stderr


@pytest.fixture(scope="module")
def packages() -> dict[str, dict[str, str]]:
    """The paper packages as the code generates them now: folder -> file -> text."""
    return export.generated_files()


@pytest.fixture(scope="module", params=["double", "float"])
def precision(request) -> str:
    return request.param


@pytest.fixture(scope="module")
def package_dir(packages, precision, tmp_path_factory) -> Path:
    """One package written to a temporary folder."""
    out = tmp_path_factory.mktemp(f"pkg_{precision}")
    export.write_package(packages[f"rmfc_paper_{precision}"], out)
    return out


@pytest.fixture(scope="module")
def paper():
    """(config, controller, theta0, plant integrator, x0) of the paper arm."""
    arm = derive.paper_arm()
    config = export.config_for(arm, ExportOptions())
    controller = build_controller(config)
    theta0 = random_theta0(config, export.DEFAULT_SEED)
    plant = plant_integrator(derive.derive_dynamics(arm), config, TS)
    x0 = np.r_[config.reference.q0, config.reference.qd0]
    return config, controller, theta0, plant, x0


@functools.cache
def paper_coupling() -> float:
    """rho of the packages' implicit step: `discrete.design_coupling` of the paper arm's
    own model (the golden packages are designed on the real arm, paper_2link)."""
    arm = derive.paper_arm()
    controller = build_controller(export.config_for(arm, ExportOptions()))
    return discrete.design_coupling(controller, derive.derive_dynamics(arm).H)


def casadi_step(controller, effort=None) -> ca.Function:
    """The packages' step (implicit, the default) in CasADi: `discrete.discrete_step`."""
    return discrete.discrete_step(controller, TS, export.DEFAULT_DISCRETISATION, effort,
                                  paper_coupling())


@pytest.fixture(scope="module")
def casadi_reference(paper):
    """The sampled-data loop with the step evaluated by CasADi (the reference)."""
    _, controller, theta0, plant, x0 = paper
    devices = Devices(export.DEFAULT_DISCRETISATION, coupling=paper_coupling())
    return casadi_run(controller, plant, theta0, x0, round(HORIZON / TS), TS, devices=devices)


def host(packages, precision: str) -> HostController:
    ctl = HostController(packages[f"rmfc_paper_{precision}"], PREFIX)
    assert ctl.init() == 0
    return ctl


# --- options and the post-processor --------------------------------------------------------


@pytest.mark.parametrize(
    "prefix", ["", "1abc", "a-b", "../x", "a b", "_x", "int", "sin", "sinf", "é", "x" * 32, 3]
)
def test_prefix_must_be_a_safe_c_identifier(prefix):
    with pytest.raises(ExportOptionsError, match="--prefix"):
        export.validate_prefix(prefix)


def test_prefix_accepts_identifiers():
    assert export.validate_prefix("arm2_ctl") == "arm2_ctl"


@pytest.mark.parametrize(
    "changes, option",
    [
        ({"precision": "half"}, "--precision"),
        ({"sample_time": 0.0}, "--sample-time"),
        ({"sample_time": float("nan")}, "--sample-time"),
        ({"sample_time": float("inf")}, "--sample-time"),
        ({"rule_base": "diagonal"}, "--rule-base"),
        ({"seed": -1}, "--seed"),
    ],
)
def test_bad_options_name_the_option(changes, option):
    with pytest.raises(ExportOptionsError, match=option):
        export.validate_options(ExportOptions(**changes))


def test_tokenize_round_trips():
    src = '#include <math.h>\n/* c */ int f(double x) { return x > 1. ? "a;{" [0] : 2; }\n'
    assert export.render(export.tokenize(src)) == src


def test_single_precision_rewrites_literals_and_calls_only():
    src = (
        "r = 1. + 2.5e-3 * exp(x) + 10 + 0x1p3 + 3.f + sqrt (y) - 1e10;\n"
        'exponent = sin; w = sinus(x); /* 4.0 sin(x) */ s = "1.5 cos(";\n'
    )
    out = export.to_single_precision(src)
    assert out == (
        "r = 1.f + 2.5e-3f * expf(x) + 10 + 0x1p3 + 3.f + sqrtf (y) - 1e10f;\n"
        'exponent = sin; w = sinus(x); /* 4.0 sin(x) */ s = "1.5 cos(";\n'
    )


def test_top_level_split_finds_functions_and_tables():
    src = (
        "#define A 1\nstatic const int t[2] = {1, 2};\n"
        "static int f(int x) { int y = x; return y + t[0]; }\nint g(void) { return f(1); }\n"
    )
    items = export.split_top_level(export.tokenize(src))
    named = {(it.name, it.is_function) for it in items if not it.is_pp}
    assert named == {("t", False), ("f", True), ("g", True)}
    kept = export.reachable_items(items, ["f"])
    assert [it.name for it in kept] == ["t", "f"]


# --- the package's bytes -------------------------------------------------------------------


def test_generated_packages_match_the_code(packages):
    """generated/ is what the code produces now, byte for byte (RMFC_UPDATE_GOLDEN=1 or
    `python -m rmfc_codegen.export --update-generated` rewrites it). The packages state
    their Cortex-M4 stack and text only where arm-none-eabi-gcc is installed."""
    need("arm-none-eabi-gcc")
    if os.environ.get("RMFC_UPDATE_GOLDEN") == "1":
        export.update_generated(GENERATED)
    problems = []
    for folder, files in packages.items():
        root = GENERATED / folder
        on_disk = {p.name for p in root.iterdir()} if root.exists() else set()
        if on_disk != set(files):
            problems.append(f"{folder}: files {sorted(on_disk)} != {sorted(files)}")
        for name, text in files.items():
            path = root / name
            old = path.read_bytes().decode() if path.exists() else ""
            if old != text:
                diff = difflib.unified_diff(
                    old.splitlines(), text.splitlines(), f"committed/{name}", f"now/{name}", n=1
                )
                problems.append("\n".join(list(diff)[:40]))
    assert not problems, "generated/ is stale (RMFC_UPDATE_GOLDEN=1 to rewrite):\n" + "\n".join(
        problems
    )


def test_export_is_deterministic(packages):
    again = export.export_package(
        derive.paper_arm(), export.PAPER_ARM_NAME, ExportOptions(prefix=PREFIX, precision="float")
    )
    assert again == packages["rmfc_paper_float"]


def test_package_is_self_contained(packages):
    """No host paths, no malloc, only <math.h>, no mutable file-scope data, versions+hash."""
    for files in packages.values():
        for name, text in files.items():
            assert not re.search(r"/(work|root|home|tmp|usr)/", text), name
        src, hdr = files[f"{PREFIX}.c"], files[f"{PREFIX}.h"]
        assert re.findall(r"#include\s*\S+", src) == ["#include <math.h>", f'#include "{PREFIX}.h"']
        assert "#include" not in hdr
        code_ids = {t.text for t in export.tokenize(src) if t.kind == "id"}
        forbidden = {"malloc", "calloc", "realloc", "free", "memcpy", "printf", "casadi_zeros"}
        assert not code_ids & forbidden
        for item in export.split_top_level(export.tokenize(src)):
            if not item.is_pp and not item.is_function:
                words = {t.text for t in item.tokens if t.kind == "id"}
                if "typedef" not in words:
                    assert "const" in words, f"mutable file-scope object {item.name}"
        assert "rmfc-codegen 0.1.0" in hdr and f"CasADi {ca.__version__}" in hdr
        assert re.search(r'_CONFIG_SHA256 "[0-9a-f]{64}"', hdr)


def test_float_package_has_no_double(packages):
    src = packages["rmfc_paper_float"][f"{PREFIX}.c"]
    toks = export.tokenize(src)
    assert not [t.text for t in toks if t.kind == "id" and t.text == "double"]
    lits = [t.text for t in toks if t.kind == "num" and export.is_floating_literal(t.text)]
    assert not lits, lits[:5]
    calls = {t.text for t in toks if t.kind == "id" and t.text in export.DOUBLE_MATH}
    assert not calls, calls


def test_cli_writes_the_package(tmp_path, capsys):
    arm = Path(derive.__path__[0]) / "arms" / "paper_2link.toml"
    rc = main(
        ["export-c", str(arm), "--out", str(tmp_path), "--prefix", "ctl", "--precision", "float"]
    )
    assert rc == 0
    names = {p.name for p in tmp_path.iterdir()}
    # the package's six files, and the manifest of what this command wrote (cli/common.py)
    assert names == {"ctl.h", "ctl.c", "README.md", "Makefile", "CMakeLists.txt", "example_main.c",
                     ".rmfc-manifest.json"}
    assert main(["export-c", str(arm), "--out", str(tmp_path), "--prefix", "../evil"]) == 2
    assert "--prefix" in capsys.readouterr().err


# --- compilers and checkers --------------------------------------------------------------


def test_compiles_warning_free(package_dir):
    gcc = need("gcc")
    sh(gcc, *CFLAGS, "-O2", "-c", f"{PREFIX}.c", "-o", "lib.o", cwd=package_dir)
    sh(
        gcc,
        *CFLAGS,
        "-O2",
        "example_main.c",
        f"{PREFIX}.c",
        "-lm",
        "-o",
        "example",
        cwd=package_dir,
    )


# --inline-suppr: the only suppressions are the variableScope marks on CasADi's runtime
# helpers (C89-style loop counters; a style hint, kept as CasADi writes them), see
# export.ctext.annotate_helper. Everything else of warning/style/performance/portability counts.
CPPCHECK_ARGS = ("--std=c99", "--inline-suppr", "--quiet", "--error-exitcode=1",
                 "--enable=warning,style,performance,portability",
                 "--suppress=missingIncludeSystem", ".")


@pytest.fixture(scope="module")
def cppcheck_runs(packages, tmp_path_factory) -> dict[str, tuple[int, str]]:
    """precision -> (exit code, output) of cppcheck over that package. Both checks (~4 s
    each) run at once: independent single-threaded processes, so a 2-core runner does the
    two in the time of one."""
    cppcheck = need("cppcheck")
    procs = {}
    for precision in ("double", "float"):
        out = tmp_path_factory.mktemp(f"cppcheck_{precision}")
        export.write_package(packages[f"rmfc_paper_{precision}"], out)
        procs[precision] = subprocess.Popen([cppcheck, *CPPCHECK_ARGS], cwd=out, text=True,
                                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    runs = {}
    for precision, proc in procs.items():
        output, _ = proc.communicate(timeout=300)
        runs[precision] = (proc.returncode, output)
    return runs


def test_cppcheck_is_clean(cppcheck_runs, precision):
    code, output = cppcheck_runs[precision]
    assert code == 0, f"cppcheck {' '.join(CPPCHECK_ARGS)} failed:\n{output}"


def _undefined(nm: str, obj: Path) -> set[str]:
    out = sh(nm, "-u", str(obj))
    return {line.split()[-1] for line in out.splitlines() if line.strip()}


def test_cortex_m4_build(package_dir, precision):
    gcc, size, nm = (
        need(t) for t in ("arm-none-eabi-gcc", "arm-none-eabi-size", "arm-none-eabi-nm")
    )
    sh(gcc, *CFLAGS, *M4_FLAGS, "-c", f"{PREFIX}.c", "-o", "m4.o", cwd=package_dir)
    text, data, bss = map(int, sh(size, "m4.o", cwd=package_dir).splitlines()[1].split()[:3])
    undefined = _undefined(nm, package_dir / "m4.o")
    allowed = MATH | GCC_SUPPORT
    soft = {s for s in undefined if SOFT_DOUBLE.match(s)}
    if precision == "float":
        assert not soft, f"float package pulls in soft double: {sorted(soft)}"
    assert undefined - allowed - soft == set(), sorted(undefined)
    assert data == 0 and bss == 0, "mutable static data in the package"
    # Without loop-to-memcpy, nothing beyond the math library (and libgcc's soft double).
    sh(
        gcc,
        *CFLAGS,
        *M4_FLAGS,
        "-fno-tree-loop-distribute-patterns",
        "-c",
        f"{PREFIX}.c",
        "-o",
        "m4n.o",
        cwd=package_dir,
    )
    plain = _undefined(nm, package_dir / "m4n.o")
    assert plain - MATH - soft == set(), sorted(plain)
    ctl = host_state_size(package_dir)
    print(
        f"\n[{precision}] Cortex-M4 -O2: flash (text+data) {text + data} B, static RAM "
        f"{data + bss} B, NAME_state {ctl} B (caller-allocated)"
    )


def host_state_size(package_dir: Path) -> int:
    hdr = (package_dir / f"{PREFIX}.h").read_text()
    m = re.search(r"About (\d+) bytes", hdr)
    return int(m.group(1)) if m else -1


def _example_output(text: str) -> np.ndarray:
    rows = [line.split() for line in text.strip().splitlines()]
    assert len(rows) == export.EXAMPLE_STEPS and all(r[1] == "0" for r in rows)
    return np.array([[float(v) for v in r[2:]] for r in rows])


def test_qemu_arm_matches_host(package_dir, precision):
    gcc, cross, qemu = need("gcc"), need("arm-linux-gnueabihf-gcc"), need("qemu-arm")
    sh(
        gcc,
        *CFLAGS,
        "-O2",
        "example_main.c",
        f"{PREFIX}.c",
        "-lm",
        "-o",
        "ex_host",
        cwd=package_dir,
    )
    sh(
        cross,
        *CFLAGS,
        "-O2",
        "-static",
        "example_main.c",
        f"{PREFIX}.c",
        "-lm",
        "-o",
        "ex_arm",
        cwd=package_dir,
    )
    on_host = _example_output(sh(str(package_dir / "ex_host")))
    on_arm = _example_output(sh(qemu, str(package_dir / "ex_arm")))
    scale = np.abs(on_host).max()
    tol = 1e-12 if precision == "double" else 1e-5
    np.testing.assert_allclose(on_arm, on_host, rtol=0, atol=tol * scale)


def test_cmake_build_matches_make(package_dir, precision):
    """The package's CMakeLists.txt configures and builds with the host gcc, and its example
    prints what the Makefile build's example prints."""
    cmake, make, gcc = need("cmake"), need("make"), need("gcc")
    build = package_dir / "cmake-build"
    sh(
        cmake,
        "-S",
        str(package_dir),
        "-B",
        str(build),
        f"-DCMAKE_C_COMPILER={gcc}",
        "-DCMAKE_BUILD_TYPE=Release",
    )
    sh(cmake, "--build", str(build))
    assert (build / f"lib{PREFIX}.a").is_file()
    by_cmake = _example_output(sh(str(build / f"{PREFIX}_example")))
    sh(make, "-C", str(package_dir), f"CC={gcc}", "example")
    by_make = _example_output(sh(str(package_dir / "example")))
    tol = 1e-12 if precision == "double" else 1e-5
    np.testing.assert_allclose(by_cmake, by_make, rtol=0, atol=tol * np.abs(by_make).max())


def test_work_array_is_large_enough(package_dir, precision):
    """The work array NAME_SZ_W is what export.pack_work computed, far below CasADi's VM
    figure: the example under AddressSanitizer (the state is a static object with redzones
    after it, w its last member) runs clean and prints what the plain build prints."""
    gcc = need("gcc")
    hdr = (package_dir / f"{PREFIX}.h").read_text()
    sz_w = int(re.search(r"_SZ_W (\d+)", hdr).group(1))
    assert sz_w < 3 * 625, sz_w  # mu, one block and small vectors (VM: 9.7k)
    assert re.search(r"_SZ_IW 0 ", hdr) and "    rmfc_paper_real w[RMFC_PAPER_SZ_W];" in hdr
    asan = ["-fsanitize=address", "-fno-omit-frame-pointer", "-g"]
    proc = subprocess.run(
        [gcc, "-std=c99", "-O1", *asan, "example_main.c", f"{PREFIX}.c", "-lm", "-o", "ex_asan"],
        cwd=package_dir,
        capture_output=True,
        text=True,
        timeout=300,
    )
    if proc.returncode != 0:
        if os.environ.get("CI"):
            pytest.fail(f"gcc -fsanitize=address fails in CI:\n{proc.stderr}")
        pytest.skip(f"no AddressSanitizer runtime: {proc.stderr[-200:]}")
    checked = _example_output(sh(str(package_dir / "ex_asan")))
    sh(
        gcc,
        "-std=c99",
        "-O2",
        "example_main.c",
        f"{PREFIX}.c",
        "-lm",
        "-o",
        "ex_plain",
        cwd=package_dir,
    )
    np.testing.assert_array_equal(checked, _example_output(sh(str(package_dir / "ex_plain"))))


# --- the exported controller on this machine ---------------------------------------------


def _state_cases(controller, theta0, rng):
    """(z, xbar, t) cases for the step: inside and outside the dead zone per joint, and
    parameters on and past the box walls (the projection active)."""
    config = controller.config
    ad, n, n_th, rules = config.adaptation, controller.n, controller.n_theta, controller.rules
    z0 = export.initial_z(controller, theta0)
    cases = []
    for k in range(12):
        z = z0 + rng.normal(0, 0.01, z0.size)
        if k % 3 == 2:  # push some parameters past their walls, both ways
            m = min(20, rules // 4)
            for i in range(n):
                beta, omega = 2 * n + i * n_th, 2 * n + i * n_th + rules
                z[beta : beta + 2 * m : 2] = ad.beta_max[i] + rng.uniform(-0.002, 0.008, m)
                z[omega : omega + 2 * m : 2] = ad.omega_min[i] + rng.uniform(-0.008, 0.002, m)
                z[omega + 2 * m + 1 : omega + 4 * m + 1 : 2] = ad.omega_max[i] + 0.003
            z[-n:] = np.array(ad.vartheta_max) + 0.002
        xbar = z[: 2 * n].copy()  # the reference's own state: s = 0, every joint in its zone
        if k % 4:  # joint k % n (or all) out of its dead zone
            joints = range(n) if k % 4 == 3 else [k % n]
            for i in joints:
                xbar[i] += rng.normal(0, 0.4)
                xbar[n + i] += rng.normal(0, 0.4)
        cases.append((z, xbar, rng.uniform(0, 20)))
    return cases


@pytest.mark.parametrize("rule_base", ["grid", "per-joint"])
def test_embedded_step_equals_sampled_step(rule_base):
    """export.embedded_step (what the C is generated from: chunked, block by block, dead
    zone skipped) gives the same bits as export.sampled_step (the controller's own control,
    adaptation and reference Functions composed), in and out of the dead zone and at the
    box walls."""
    config = export.config_for(derive.paper_arm(), ExportOptions(rule_base=rule_base))
    controller = build_controller(config)
    theta0 = random_theta0(config, 3)
    reference = export.sampled_step(controller, TS)
    embedded = export.embedded_step(controller, TS)
    covered = np.zeros(export.state_size(controller), dtype=int)
    for start, length in embedded.segments:
        covered[start : start + length] += 1
    assert np.all(covered == 1)
    gates = set()
    lower, upper = (np.asarray(b).ravel() for b in export.step.theta_box(controller))
    for z, xbar, t in _state_cases(controller, theta0, np.random.default_rng(7)):
        z1, tau = (np.asarray(v).ravel() for v in reference(z, xbar, t, theta0))
        out = [np.asarray(v).ravel(order="F") for v in embedded.function(z, xbar, t, theta0)]
        got = np.empty_like(z1)
        for (start, length), part in zip(embedded.segments, out[1:], strict=True):
            got[start : start + length] = part
        np.testing.assert_array_equal(out[0], tau)
        np.testing.assert_array_equal(got, z1)
        kept = np.clip(z, lower, upper)  # a joint in its dead zone: only the clamp acts
        gates.add(
            tuple(
                np.not_equal(
                    z1[2 * controller.n : -controller.n], kept[2 * controller.n : -controller.n]
                )
                .reshape(controller.n, -1)
                .any(axis=1)
            )
        )
    assert len(gates) >= 3, gates  # no joint / one joint / both joints adapting


def test_first_step_matches_casadi(packages, paper, precision):
    _, controller, theta0, _, x0 = paper
    step = casadi_step(controller)
    z0 = export.initial_z(controller, theta0, export.DEFAULT_DISCRETISATION)
    xbar = x0 + np.array([0.1, -0.2, 0.3, -0.4])
    z1, tau = (np.asarray(v).ravel() for v in step(z0, xbar, 0.25, theta0))
    ctl = host(packages, precision)
    status, tau_c = ctl.step(0.25, xbar[:2], xbar[2:])
    assert status == 0
    rtol = 1e-14 if precision == "double" else 1e-5
    np.testing.assert_allclose(tau_c, tau, rtol=rtol, atol=rtol * np.abs(tau).max())
    np.testing.assert_allclose(ctl.z(), z1, rtol=rtol, atol=rtol * np.abs(z1).max())


def test_closed_loop_double_matches_casadi(packages, paper, casadi_reference):
    """20 s sampled-data loop (CVODES plant): exported C through cffi vs the CasADi step
    (`discrete.discrete_step`, implicit): the same operations in the same order, so the
    same bits at every sample, q and tau alike."""
    _, _, _, plant, x0 = paper
    ctl = host(packages, "double")
    got = run(plant, ctl.as_step_fn(), x0, len(casadi_reference.tau), TS)
    assert not got.status.any()
    np.testing.assert_array_equal(got.tau, casadi_reference.tau)
    np.testing.assert_array_equal(got.q, casadi_reference.q)


def test_closed_loop_float_matches_casadi(packages, paper, casadi_reference):
    """Float C vs the double CasADi loop over 20 s (implicit step).

    The explicit step chattered (tanh(s phi / eps) with a loop gain per sample above 2), so
    rounding the initial state to float moved q by 0.047 rad within 20 s and only the
    tracking quality could be compared. The implicit robust term is a contraction per
    sample (docs/discrete-rmfc.md), so float rounding (6e-8 relative) stays small: checked
    pointwise 1e-4 rad over the whole 20 s (measured 1.1e-6) and the RMS of q - qM over
    10-20 s within 1 % of the double loop's per joint (measured 0.003 %).
    """
    _, controller, _, plant, x0 = paper
    ctl = host(packages, "float")
    got = run(plant, ctl.as_step_fn(), x0, len(casadi_reference.tau), TS)
    assert not got.status.any()
    assert np.abs(got.q - casadi_reference.q).max() <= 1e-4
    qm = reference_trajectory(controller, len(casadi_reference.tau), TS)
    half = len(qm) // 2
    rms_float = np.sqrt(np.mean((got.q - qm)[half:] ** 2, axis=0))
    rms_double = np.sqrt(np.mean((casadi_reference.q - qm)[half:] ** 2, axis=0))
    np.testing.assert_allclose(rms_float, rms_double, rtol=0.01)


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
@pytest.mark.parametrize("where", ["qbar", "qdbar"])
def test_non_finite_input_is_rejected_untouched(packages, precision, bad, where):
    """Refused before anything is written: z, k and q_last byte-identical; only the
    counters of refused samples (rejected, missed) move."""
    ctl = host(packages, precision)
    q, qd = np.array([-1.4, -1.1]), np.array([0.1, 0.2])
    assert ctl.step(None, q, qd)[0] == 0
    before, k, last = ctl.z_bytes(), int(ctl.state.k), list(ctl.state.q_last)
    (q if where == "qbar" else qd)[1] = bad
    status, tau = ctl.step(None, q, qd)
    assert status == int(ctl.lib.RMFC_PAPER_ERR_INPUT)
    assert np.all(tau == 0.0)
    assert ctl.z_bytes() == before and int(ctl.state.k) == k and list(ctl.state.q_last) == last
    assert (int(ctl.state.rejected), int(ctl.state.missed)) == (1, 1)


def test_step_that_would_overflow_keeps_the_state(packages, precision):
    """A finite but absurd measurement (the gate open, so that it reaches the step) makes
    tau s overflow in the adaptation law: error, safe torque, z untouched; the next good
    step equals that of an untouched twin."""
    ctl, twin = host(packages, precision), host(packages, precision)
    big = (1e300,) * 2 if precision == "double" else (1e38,) * 2
    for c in (ctl, twin):
        assert c.set_limits(q_min=tuple(-b for b in big), q_max=big, qd_max=big, dq_max=big) == 0
    q, qd = np.array([-1.4, -1.1]), np.array([0.1, 0.2])
    huge = 1e200 if precision == "double" else 1e30
    z_before = ctl.z().copy()
    status, tau = ctl.step(0.0, np.array([huge, -1.1]), qd)
    assert status == int(ctl.lib.RMFC_PAPER_ERR_NONFINITE)
    assert np.all(tau == 0.0)
    np.testing.assert_array_equal(ctl.z(), z_before)
    assert ctl.step(0.0, q, qd)[1].tolist() == twin.step(0.0, q, qd)[1].tolist()
    np.testing.assert_array_equal(ctl.z(), twin.z())


def test_two_controllers_do_not_interfere(packages):
    """Re-entrancy: interleaving two controllers gives each the result it has alone."""
    a, b, alone = (host(packages, "double") for _ in range(3))
    for k in range(20):
        t = k * TS
        qa, qb = np.array([-1.5 + 0.01 * k, -1.2]), np.array([0.3, 0.4 - 0.02 * k])
        ta, tb = a.step(t, qa, -qa)[1], b.step(t, qb, qb)[1]
        assert ta.tolist() == alone.step(t, qa, -qa)[1].tolist()
        assert not np.array_equal(ta, tb)


@pytest.mark.parametrize("discretisation, solver", [
    ("implicit", "cvodes"), ("explicit", "cvodes"), ("implicit", "rk4")])
def test_sampled_cli_runs_both_controllers(tmp_path, capsys, discretisation, solver):
    """`rmfc sampled`: the exported and the CasADi controller give the same loop (double),
    in either discretisation (issue 11: both forms in both controllers), on either plant
    solver (rk4: the exported controller's whole loop in C, `experiments.c_loop`)."""
    arm = Path(derive.__path__[0]) / "arms" / "paper_2link.toml"
    outs = {}
    for controller in ("exported", "casadi"):
        out = tmp_path / controller
        args = ["sampled", str(arm), "--horizon", "0.2", "--controller", controller,
                "--discretisation", discretisation, "--plant-solver", solver]
        assert main([*args, "--out", str(out)]) == 0
        csv = out / "results.csv"
        outs[controller] = np.loadtxt(csv, delimiter=",", skiprows=1)
    assert outs["exported"].shape == (201, 10)
    np.testing.assert_allclose(outs["exported"][:, 1:7], outs["casadi"][:, 1:7], atol=1e-12)
    assert "failed steps: 0" in capsys.readouterr().out
    assert main(["sampled", str(arm), "--horizon", "-1"]) == 2


def test_reference_trajectory_is_the_controllers_own(packages, paper):
    """sampled_loop.reference_trajectory reproduces the qM the exported controller carries."""
    _, controller, _, _, _ = paper
    ctl = host(packages, "double")
    for k in range(50):
        ctl.step(k * TS, np.array([-1.5, -1.2]), np.zeros(2))
    qm = reference_trajectory(controller, 50, TS)
    np.testing.assert_allclose(ctl.z()[:2], qm[-1], rtol=0, atol=1e-15)


def test_nominal_theta0_option(tmp_path):
    """--theta0 nominal embeds the least-squares fit to the arm file's own model."""
    arm = Path(derive.__path__[0]) / "arms" / "paper_2link_nominal.toml"
    assert main(["export-c", str(arm), "--out", str(tmp_path), "--theta0", "nominal"]) == 0
    src = (tmp_path / "rmfc.c").read_text()
    assert "fitted to the arm's model" in src and "--theta0 nominal" in src


def test_other_arm_per_joint_exports_and_runs(tmp_path):
    """A non-paper arm gets the configuration rmfc_codegen.arms derives for it (n = 3)."""
    gcc = need("gcc")
    arm = Path(derive.__path__[0]) / "arms" / "planar_3link.toml"
    args = ["export-c", str(arm), "--out", str(tmp_path), "--rule-base", "per-joint"]
    assert main([*args, "--prefix", "p3", "--precision", "float"]) == 0
    assert "#define P3_N 3 " in (tmp_path / "p3.h").read_text()
    sh(gcc, *CFLAGS, "-O2", "example_main.c", "p3.c", "-lm", "-o", "ex", cwd=tmp_path)
    rows = [line.split() for line in sh(str(tmp_path / "ex")).splitlines()]
    assert len(rows) == export.EXAMPLE_STEPS and all(r[1] == "0" and len(r) == 5 for r in rows)


def test_uninitialised_state_is_refused(packages, precision):
    ctl = HostController(packages[f"rmfc_paper_{precision}"], PREFIX)  # zeroed, no init
    status, tau = ctl.step(0.0, np.zeros(2), np.zeros(2))
    assert status == int(ctl.lib.RMFC_PAPER_ERR_ARGUMENT) and np.all(tau == 0.0)


@pytest.mark.parametrize("theta0", ["random", "nominal"])
def test_a_given_theta0_gives_the_package_it_would_fit(theta0):
    """export_package(..., theta0) with the caller's own make_theta0 (what the sampled loop
    passes, to solve the nominal fit once) writes the same bytes as without it."""
    arm = derive.paper_arm(nominal=True)
    options = ExportOptions(prefix="same", rule_base="per-joint", theta0=theta0)
    given = export.make_theta0(arm, export.config_for(arm, options), options)
    assert export.export_package(arm, "a.toml", options, given) == export.export_package(
        arm, "a.toml", options)
