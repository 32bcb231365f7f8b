"""The exported step under abuse (issue 16): what NAME_step promises for any input.

docs/export.md, "What the exported step promises": one test (or group) per guarantee.
1. the box: theta and vartheta stay in their box plus eps_theta after every step, for
   outliers of every size on every input (gate off, so the step itself is tested);
2. the plausibility gate: a sample outside q, qd or jump bounds is refused, torque 0, state
   untouched but the counters; bounds overridable at export and in the state;
3. NaN and infinity are refused also when the package is built with -ffast-math;
4. aliasing: tau_out may be qbar or qdbar;
5. time: the float package's reference model at sample 10^8 agrees with the double one;
6. the libFuzzer target (tests/fuzz/step_fuzz.c) under ASan and UBSan.
"""

from __future__ import annotations

import math
import os
import shutil
import subprocess
from fractions import Fraction
from pathlib import Path

import numpy as np
import pytest

import derive
from rmfc_codegen import export
from rmfc_codegen.build import build_controller
from rmfc_codegen.cli import main
from rmfc_codegen.errors import ExportOptionsError
from rmfc_codegen.export import ExportOptions, HostController
from rmfc_codegen.export.limits import phase_increments, reduced_time, reference_periods
from tests.test_export import need, sh

PREFIX = "rmfc_paper"
UP = PREFIX.upper()
FUZZ = Path(__file__).resolve().parent / "fuzz"
LONG_RUN = bool(os.environ.get("RMFC_LONG_RUN"))
# libFuzzer's time over both precisions: a minute with RMFC_LONG_RUN=1, 10 s in the default
# suite (CI's 10-minute budget; the two sanitizer builds, ~10 s each, come on top); an
# RMFC_FUZZ_SECONDS given overrides both.
FUZZ_SECONDS_LONG, FUZZ_SECONDS_DEFAULT = 60, 10
FUZZ_SECONDS = int(os.environ.get(
    "RMFC_FUZZ_SECONDS", FUZZ_SECONDS_LONG if LONG_RUN else FUZZ_SECONDS_DEFAULT))
Q, QD = np.array([-1.4, -1.1]), np.array([0.1, 0.2])  # a clean sample near the start
# Outliers of every size, both signs (float: up to 1e30 so that the input is finite).
SIZES = (1e-3, 0.1, 1.0, 4.0, 10.0, 1e3, 1e6, 1e12, 1e30)


EACH = pytest.mark.parametrize("precision", export.PRECISIONS)


@pytest.fixture(scope="module")
def packages() -> dict[str, dict[str, str]]:
    return export.generated_files()


@pytest.fixture(scope="module")
def controller():
    return build_controller(export.config_for(derive.paper_arm(), ExportOptions()))


def host(packages, precision: str, wide: bool = False) -> HostController:
    ctl = HostController(packages[f"rmfc_paper_{precision}"], PREFIX)
    assert ctl.init() == 0
    if wide:  # the gate open: every finite sample reaches the step
        big = 1e300 if precision == "double" else 1e38
        assert ctl.set_limits(q_min=(-big,) * 2, q_max=(big,) * 2, qd_max=(big,) * 2,
                              dq_max=(big,) * 2) == 0
    return ctl


def status(ctl: HostController, name: str) -> int:
    return int(getattr(ctl.lib, f"{UP}_{name}"))


def box(controller, precision: str) -> tuple[np.ndarray, np.ndarray]:
    """The bounds of z the step keeps, rounded as the package's literals are (the packages'
    default implicit step: delta and s^ unbounded)."""
    lo, hi = export.step.theta_box(controller, export.DEFAULT_DISCRETISATION)
    if precision == "float":
        lo, hi = lo.astype(np.float32).astype(float), hi.astype(np.float32).astype(float)
    return lo, hi


def counters(ctl: HostController) -> tuple[int, int]:
    return int(ctl.state.rejected), int(ctl.state.missed)


# --- 1. the box ---------------------------------------------------------------------------


@EACH
def test_box_is_kept_for_outliers_on_every_input(packages, precision, controller):
    """Gate open: an outlier of every size and sign on each of q1, q2, qd1, qd2, each
    followed by clean samples; after every step theta and vartheta are in the box plus
    eps_theta (the issue's q1 = 1000 drove omega^(N+1) of joint 1 to -2.55)."""
    ctl = host(packages, precision, wide=True)
    lo, hi = box(controller, precision)
    statuses = set()
    for where in range(4):
        for size in SIZES:
            for sign in (1.0, -1.0):
                x = np.r_[Q, QD]
                x[where] += sign * size
                for sample in (x, np.r_[Q, QD], np.r_[Q, QD]):
                    code, tau = ctl.step(None, sample[:2], sample[2:])
                    statuses.add(code)
                    z = ctl.z()
                    assert np.all(z >= lo) and np.all(z <= hi), (where, size, sign)
                    assert code != 0 or np.all(np.isfinite(tau))
    assert 0 in statuses


@EACH
def test_issue_glitch_no_longer_corrupts(packages, precision, controller):
    """The issue's case: one q1 = 1000 rad sample, then 10 s of clean samples. Default
    gate: refused, torque 0, z untouched. Gate open: omega^(N+1) of joint 1 stays in
    [omega_min - eps, omega_max + eps] and ghat > 0 (it was -2.55, then -2.30)."""
    ad = controller.config.adaptation
    last = 2 * controller.n + controller.n_theta - 1  # omega_1^(N+1)
    gated = host(packages, precision)
    gated.step(None, Q, QD)
    z = gated.z_bytes()
    code, tau = gated.step(None, np.array([1000.0, Q[1]]), QD)
    assert code == status(gated, "ERR_GATE") and np.all(tau == 0)
    assert gated.z_bytes() == z and counters(gated) == (1, 1)
    ctl = host(packages, precision, wide=True)
    ctl.step(None, np.array([1000.0, Q[1]]), QD)
    for _ in range(10_000):
        assert ctl.step(None, Q, QD)[0] == 0
        omega_last = ctl.z()[last]
        assert ad.omega_min[0] - ad.eps_theta - 1e-7 <= omega_last
        assert omega_last <= ad.omega_max[0] + ad.eps_theta + 1e-7


# --- 2. the plausibility gate -------------------------------------------------------------


@EACH
def test_gate_refuses_implausible_samples_untouched(packages, precision):
    ctl = host(packages, precision)
    lim = ctl.state.limits
    q_max, qd_max, dq_max = lim.q_max[0], lim.qd_max[1], lim.dq_max[0]
    assert ctl.step(None, Q, QD)[0] == 0
    bad = [
        (np.array([Q[0] + 1.5 * dq_max, Q[1]]), QD),  # a jump from the last sample
        (np.array([q_max * 1.01, Q[1]]), QD),  # q beyond its bound
        (np.array([-q_max * 1.01, Q[1]]), QD),
        (Q, np.array([QD[0], qd_max * 1.01])),  # qd beyond its bound
        (Q, np.array([QD[0], -qd_max * 1.01])),
    ]
    for count, (q, qd) in enumerate(bad, start=1):
        before, k = ctl.z_bytes(), int(ctl.state.k)
        code, tau = ctl.step(None, q, qd)
        assert code == status(ctl, "ERR_GATE")
        assert np.all(tau == 0) and ctl.z_bytes() == before and int(ctl.state.k) == k
        assert counters(ctl) == (count, count)
    # after 5 refused samples a jump up to 6 dq_max is plausible again (the arm moved on)
    assert ctl.step(None, np.array([Q[0] + 4 * dq_max, Q[1]]), QD)[0] == 0
    assert counters(ctl) == (5, 0) and int(ctl.state.k) == 2


@EACH
def test_gate_defaults_and_overrides(packages, precision):
    ctl = host(packages, precision)
    lim = ctl.state.limits
    # paper arm: +-pi widened by 10 % of 2 pi; qd from the reference; dq = 20 qd_max Ts
    assert lim.q_max[0] == pytest.approx(1.2 * math.pi, rel=1e-6)
    assert lim.q_min[1] == pytest.approx(-1.2 * math.pi, rel=1e-6)
    assert 4 < lim.qd_max[0] < 20 and lim.dq_max[0] == pytest.approx(
        20 * lim.qd_max[0] * 1e-3, rel=1e-6)
    assert ctl.set_limits(q_max=(-1.45, 0.0)) == 0
    assert ctl.step(None, Q, QD)[0] == status(ctl, "ERR_GATE")  # -1.4 > -1.45
    for bad in ({"q_min": (0.0, -1.0), "q_max": (0.0, 1.0)}, {"qd_max": (0.0, 1.0)},
                {"dq_max": (-1.0, 1.0)}):
        assert ctl.set_limits(**bad) == status(ctl, "ERR_ARGUMENT")
    assert ctl.set_limits(qd_max=(math.nan, 1.0)) == status(ctl, "ERR_INPUT")
    assert ctl.state.limits.q_max[0] == pytest.approx(-1.45)  # refused: unchanged


def test_gate_bounds_at_export(tmp_path):
    files = export.export_package(
        derive.paper_arm(), "paper", ExportOptions(prefix="gate", q_max=(1.0, 2.0),
                                                   dq_max=(0.5, 0.25)))
    ctl = HostController(files, "gate")
    assert ctl.init() == 0
    lim = ctl.state.limits
    assert (lim.q_max[0], lim.q_max[1], lim.dq_max[0], lim.dq_max[1]) == (1.0, 2.0, 0.5, 0.25)
    assert lim.q_min[0] == pytest.approx(-1.2 * math.pi)
    for bad in ({"q_max": (1.0,)}, {"qd_max": (1.0, -1.0)}, {"q_min": (5.0, 0.0)},
                {"dq_max": (math.inf, 1.0)}):
        with pytest.raises(ExportOptionsError, match="--"):
            export.export_package(derive.paper_arm(), "paper", ExportOptions(**bad))


# --- 3. -ffast-math -----------------------------------------------------------------------

FAST_MATH_MAIN = r"""
#include <stdio.h>
#include <stdlib.h>
#include "rmfc_paper.h"
static rmfc_paper_state s;
int main(int argc, char **argv)
{
    rmfc_paper_real q[2] = {-1.4f, -1.1f}, qd[2] = {0.1f, 0.2f}, tau[2];
    int i;
    (void)argc;
    if (rmfc_paper_init(&s, 0) != 0 || rmfc_paper_step(&s, q, qd, tau) != 0) return 9;
    for (i = 1; argv[i] != 0; ++i) {
        rmfc_paper_real bad = (rmfc_paper_real)strtod(argv[i], 0);
        rmfc_paper_real qb[2] = {-1.4f, -1.1f}, qdb[2] = {0.1f, 0.2f};
        int code;
        if (i % 2) qb[1] = bad; else qdb[0] = bad;
        code = rmfc_paper_step(&s, qb, qdb, tau);
        printf("%d %d %d\n", code, tau[0] == 0 && tau[1] == 0, (int)s.k);
    }
    return 0;
}
"""


@pytest.mark.parametrize("flags", [["-O2", "-ffast-math"], ["-O3", "-ffinite-math-only"]])
@EACH
def test_nan_refused_under_fast_math(packages, precision, tmp_path, flags):
    gcc = need("gcc")
    export.write_package(packages[f"rmfc_paper_{precision}"], tmp_path)
    (tmp_path / "fast.c").write_text(FAST_MATH_MAIN)
    sh(gcc, "-std=c99", *flags, "-o", "fast", "fast.c", "rmfc_paper.c", "-lm", cwd=tmp_path)
    out = sh(str(tmp_path / "fast"), "nan", "nan", "inf", "-inf", "-nan", cwd=tmp_path)
    rows = [line.split() for line in out.splitlines()]
    assert [r[0] for r in rows] == ["1"] * 5  # ERR_INPUT, also under fast-math
    assert all(r[1] == "1" and r[2] == "1" for r in rows)  # tau 0, k still 1


# --- 4. aliasing --------------------------------------------------------------------------


@pytest.mark.parametrize("alias", ["qbar", "qdbar"])
@EACH
def test_in_place_call_is_the_separate_call(packages, precision, alias):
    """NAME_step(&s, q, qd, q): every input is read before tau_out is written."""
    ctl, twin = host(packages, precision), host(packages, precision)
    ffi, n = ctl.ffi, ctl.n
    step = getattr(ctl.lib, f"{PREFIX}_step")
    for k in range(50):
        q = Q + 0.05 * np.sin(0.1 * k + np.arange(n))
        code_twin, tau_twin = twin.step(None, q, QD)
        qb, qdb = ffi.new(f"{PREFIX}_real[]", list(q)), ffi.new(f"{PREFIX}_real[]", list(QD))
        out = qb if alias == "qbar" else qdb
        code = step(ctl.state, qb, qdb, out)
        assert code == code_twin == 0
        assert [out[i] for i in range(n)] == tau_twin.tolist()
    assert ctl.z_bytes() == twin.z_bytes()
    qb = ffi.new(f"{PREFIX}_real[]", [math.nan, 0.0])
    before = ctl.z_bytes()
    assert step(ctl.state, qb, ffi.new(f"{PREFIX}_real[]", list(QD)), qb) == status(
        ctl, "ERR_INPUT")
    assert ctl.z_bytes() == before and [qb[0], qb[1]] == [0.0, 0.0]


# --- 5. time ------------------------------------------------------------------------------


def test_reduced_time_is_exact():
    """k Ts mod P_i from the 64-bit phase increments against exact rational arithmetic, up
    to k = 10^12 (31 years at 1 kHz)."""
    ref = export.config_for(derive.paper_arm(), ExportOptions()).reference
    steps, periods = phase_increments(ref, 1e-3), reference_periods(ref)
    for k in (0, 1, 12_345, 10**8, 10**8 + 7, 10**12):
        for c, period, w in zip(steps, periods, ref.frequency, strict=True):
            exact = Fraction(k) * Fraction(1e-3) * Fraction(w) / Fraction(2 * math.pi)
            cycles = float(exact - math.floor(exact))
            got = reduced_time(k, c, period) / period
            error = min(abs(got - cycles), 1 - abs(got - cycles))
            assert error <= k * 2.0**-65 + 2.0**-47, (k, error)  # 2e-8 rad at 10^12


def _reference_after(ctl: HostController, k0: int, steps: int) -> np.ndarray:
    ctl.set_sample(k0)
    for _ in range(steps):
        q = ctl.z()[:2]
        assert ctl.step(None, q, np.zeros(2))[0] == 0
    return ctl.z()[:4]


def test_float_reference_at_sample_1e8_matches_double(packages):
    """From sample 10^8 (27.8 h at 1 kHz) on, 4 s of the float package's reference model
    against the double package's (t = k Ts in double): the float time base keeps the
    phase (with t += Ts in float, t stopped advancing at 32 768 s)."""
    k0, steps = 10**8 + 12_345, 4000  # a phase that k = 0 does not have
    got = _reference_after(host(packages, "float"), k0, steps)
    want = _reference_after(host(packages, "double"), k0, steps)
    np.testing.assert_allclose(got, want, atol=2e-4 * np.abs(want).max())


LONG_RUN_MAIN = r"""
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include "rmfc_paper.h"
static rmfc_paper_state s;
static const double L1[2] = {%(l1)s}, L2[2] = {%(l2)s}, A[2] = {%(a)s}, W[2] = {%(w)s},
    PH[2] = {%(ph)s};
static void rate(const double *x, double t, double *dx)
{
    int i;
    for (i = 0; i < 2; ++i) {
        dx[i] = x[2 + i];
        dx[2 + i] = L1[i] * x[i] + L2[i] * x[2 + i] + A[i] * sin(W[i] * t + PH[i]);
    }
}
int main(int argc, char **argv)
{
    const unsigned long long total = strtoull(argv[1], 0, 10);
    const double h = %(ts)s;
    double x[4] = {%(x0)s}, k1[4], k2[4], k3[4], k4[4], y[4], worst = 0;
    unsigned long long k;
    int i;
    (void)argc;
    if (rmfc_paper_init(&s, 0) != 0) return 9;
    for (k = 0; k < total; ++k) {
        const double t = (double)k * h;
        rmfc_paper_real q[2], qd[2] = {0, 0}, tau[2];
        q[0] = s.z[0]; q[1] = s.z[1];
        if (rmfc_paper_step(&s, q, qd, tau) != 0) return 8;
        rate(x, t, k1);
        for (i = 0; i < 4; ++i) y[i] = x[i] + h / 2 * k1[i];
        rate(y, t + h / 2, k2);
        for (i = 0; i < 4; ++i) y[i] = x[i] + h / 2 * k2[i];
        rate(y, t + h / 2, k3);
        for (i = 0; i < 4; ++i) y[i] = x[i] + h * k3[i];
        rate(y, t + h, k4);
        for (i = 0; i < 4; ++i) x[i] += h / 6 * (k1[i] + 2 * k2[i] + 2 * k3[i] + k4[i]);
        for (i = 0; i < 2; ++i) {
            const double d = fabs((double)s.z[i] - x[i]);
            if (d > worst) worst = d;
        }
        if ((k + 1) %% (total / 10) == 0) printf("%%llu %%.3e\n", k + 1, worst);
    }
    return 0;
}
"""


@pytest.mark.skipif(not os.environ.get("RMFC_LONG_RUN"), reason="set RMFC_LONG_RUN=1: 10^8 "
                    "samples of the float package (about 20 minutes)")
def test_float_package_runs_1e8_samples(packages, tmp_path):
    """The float package for 10^8 samples (27.8 h at 1 kHz, measurement = its own qM) in a
    C loop beside the reference model in double (RK4 at t = k Ts): qM agrees throughout."""
    gcc = need("gcc")
    ref = export.config_for(derive.paper_arm(), ExportOptions()).reference
    export.write_package(packages["rmfc_paper_float"], tmp_path)

    def row(values):
        return ", ".join(repr(float(v)) for v in values)

    (tmp_path / "long.c").write_text(LONG_RUN_MAIN % {
        "l1": row(ref.l1), "l2": row(ref.l2), "a": row(ref.amplitude), "w": row(ref.frequency),
        "ph": row(ref.phase), "ts": repr(export.DEFAULT_SAMPLE_TIME),
        "x0": row((*ref.q0, *ref.qd0))})
    sh(gcc, "-std=c99", "-O2", "-ffp-contract=off", "-o", "long", "long.c", "rmfc_paper.c",
       "-lm", cwd=tmp_path)
    proc = subprocess.run([str(tmp_path / "long"), str(10**8)], capture_output=True, text=True,
                          timeout=7200)
    assert proc.returncode == 0, proc.stderr
    out = proc.stdout
    worst = [float(line.split()[1]) for line in out.splitlines()]
    assert len(worst) == 10 and worst[-1] < 1e-3, out


# --- 6. the fuzz target -------------------------------------------------------------------


@pytest.fixture(scope="module")
def fuzz_runs(packages, controller, tmp_path_factory) -> dict[str, tuple[str, int, str]]:
    """precision -> (build failure or "", libFuzzer's exit code, its stderr) of the libFuzzer
    target built next to that package and run for RMFC_FUZZ_SECONDS / 2. Both precisions'
    builds (~10 s each, most of the time), then both runs, go at once: independent
    single-threaded processes, so a 2-core runner does the two in the time of one."""
    clang = need("clang")
    ad = controller.config.adaptation
    defines = [f"-DFUZZ_EPS_THETA={ad.eps_theta!r}",
               f"-DFUZZ_VARTHETA_MAX={{{', '.join(repr(v) for v in ad.vartheta_max)}}}"]
    builds = {}
    for precision in export.PRECISIONS:
        folder = tmp_path_factory.mktemp(f"fuzz_{precision}")
        export.write_package(packages[f"rmfc_paper_{precision}"], folder)
        shutil.copy(FUZZ / "step_fuzz.c", folder)
        cmd = [clang, "-std=c99", "-g", "-O1", "-ffp-contract=off",
               "-fsanitize=fuzzer,address,undefined", "-fno-sanitize-recover=all", *defines,
               "-o", "step_fuzz", "step_fuzz.c", "-lm"]
        builds[precision] = (folder, cmd, subprocess.Popen(
            cmd, cwd=folder, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True))
    seconds = max(1, FUZZ_SECONDS // 2)
    runs, out = {}, {}
    for precision, (folder, cmd, build) in builds.items():
        text, _ = build.communicate(timeout=300)
        if build.returncode != 0:
            out[precision] = (f"{' '.join(cmd)} failed:\n{text}", 0, "")
            continue
        log = (folder / "fuzz.log").open("w")  # a file, not a pipe: two runs write at once
        runs[precision] = (log, subprocess.Popen(
            # ru_maxrss survives exec, so the RSS limit would count this pytest process's
            # peak: no RSS limit, a limit per allocation instead.
            [str(folder / "step_fuzz"), f"-max_total_time={seconds}", "-rss_limit_mb=0",
             "-malloc_limit_mb=256", "-print_final_stats=1"],
            cwd=folder, stdout=subprocess.DEVNULL, stderr=log,
            env={**os.environ, "UBSAN_OPTIONS": "halt_on_error=1:print_stacktrace=1"}))
    for precision, (log, proc) in runs.items():
        code = proc.wait(timeout=seconds + 120)
        log.close()
        out[precision] = ("", code, Path(log.name).read_text(errors="replace"))
    return out


@EACH
def test_fuzz_target_under_asan_and_ubsan(fuzz_runs, precision):
    """libFuzzer over the step's inputs and state (tests/fuzz/step_fuzz.c: samples of any
    bits, gate open or not, in place or not, any sample counter) for RMFC_FUZZ_SECONDS / 2
    per precision under ASan and UBSan; a crash, a sanitizer report, a non-finite torque
    with status OK, a box violation or a refused sample that changed z fails."""
    failure, code, stderr = fuzz_runs[precision]
    assert not failure, failure
    assert code == 0, stderr[-4000:]
    assert "stat::number_of_executed_units" in stderr


def test_cli_gate_options_reach_the_package(tmp_path):
    """`rmfc export-c --q-min/--q-max/--qd-max/--dq-max` set NAME_export_limits, and a wrong
    count of values is one message naming the option."""
    args = ["export-c", "paper_2link", "--out", str(tmp_path / "p"), "--prefix", "g"]
    assert main([*args, "--q-min", "-1", "-2", "--q-max", "1", "2", "--qd-max", "3", "4",
                 "--dq-max", "0.5", "0.25"]) == 0
    text = (tmp_path / "p" / "g.c").read_text()
    table = text[text.index("const g_limits g_export_limits"):].split("};")[0]
    assert "{-1.0, -2.0}" in table and "{1.0, 2.0}" in table
    assert "{3.0, 4.0}" in table and "{0.5, 0.25}" in table
    assert main(["export-c", "paper_2link", "--out", str(tmp_path / "q"), "--qd-max", "1"]) == 2
