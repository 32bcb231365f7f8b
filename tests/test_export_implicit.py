"""The exported C runs the implicit step and clamps to its effort limits (issue 11): the
embedded step against `discrete.discrete_step` bit for bit, the compiled package against
it through cffi, the saturation flag and counters, the anti-windup hold, the export-time
constants (rho, lambda, lag factor) in the header and its hash, and the new options."""

from __future__ import annotations

import functools
import re

import numpy as np
import pytest

import derive
from rmfc_codegen import discrete, export
from rmfc_codegen.build import build_controller
from rmfc_codegen.cli import main
from rmfc_codegen.errors import ExportOptionsError
from rmfc_codegen.export import ExportOptions, HostController
from rmfc_codegen.initialise import random_theta0
from tests.test_export import CFLAGS, TS, need, sh

ARM = derive.paper_arm()
EFFORT = (60.0, 20.0)  # N m: below the paper reference's torques, so both joints saturate


@functools.cache
def controller(rule_base: str = "grid"):
    return build_controller(export.config_for(ARM, ExportOptions(rule_base=rule_base)))


@functools.cache
def package(prefix: str, **options) -> dict[str, str]:
    return export.export_package(ARM, "paper_2link.toml", ExportOptions(prefix=prefix, **options))


def open_gate(ctl: HostController) -> None:
    """The plausibility gate open: the random samples of these tests jump."""
    big = (1e30,) * ctl.n
    assert ctl.set_limits(q_min=(-1e30,) * ctl.n, q_max=big, qd_max=big, dq_max=big) == 0


def cases(c, theta0, discretisation, rng):
    """(z, xbar, t): the reference's own state perturbed, half of them out of the dead zone,
    with a random disturbance estimate and last prediction for the implicit step."""
    z0 = discrete.initial_z(c, theta0, discretisation)
    out = []
    for k in range(8):
        z = z0 + rng.normal(0, 0.01, z0.size)
        xbar = z[: 2 * c.n] + (k % 2) * rng.normal(0, 0.3, 2 * c.n)
        out.append((z, xbar, rng.uniform(0, 20)))
    return out


def assemble(embedded, outputs, size):
    """z_next from the kernel's segments (each entry exactly once) and the flags, if any."""
    got, covered = np.empty(size), np.zeros(size, dtype=int)
    for (start, length), part in zip(embedded.segments, outputs[1:], strict=False):
        got[start: start + length] = part
        covered[start: start + length] += 1
    assert np.all(covered == 1)
    return got, (outputs[-1] if embedded.saturation else None)


@pytest.mark.parametrize("rule_base", ["grid", "per-joint"])
@pytest.mark.parametrize("discretisation, effort", [
    ("implicit", None), ("implicit", EFFORT), ("explicit", EFFORT)])
def test_embedded_step_equals_discrete_step(rule_base, discretisation, effort):
    """export.embedded_step (chunked, dead zone skipped, the hold folded into the gate) gives
    the bits of discrete.discrete_step; the saturation flags are 1 exactly where the step
    without limits asks for more than the limit."""
    c = controller(rule_base)
    theta0 = random_theta0(c.config, 3)
    limit = None if effort is None else np.array(effort)
    rho = 1.87
    reference = discrete.discrete_step(c, TS, discretisation, limit, rho)
    free = discrete.discrete_step(c, TS, discretisation, None, rho)
    embedded = export.embedded_step(c, TS, 0.0, discretisation, limit, rho)
    assert embedded.saturation == (effort is not None)
    flags_seen = set()
    for z, xbar, t in cases(c, theta0, discretisation, np.random.default_rng(11)):
        z1, tau = (np.asarray(v).ravel() for v in reference(z, xbar, t, theta0))
        outputs = [np.asarray(v).ravel(order="F") for v in embedded.function(z, xbar, t, theta0)]
        got, flags = assemble(embedded, outputs, z1.size)
        np.testing.assert_array_equal(outputs[0], tau)
        np.testing.assert_array_equal(got, z1)
        if limit is not None:
            tau_free = np.asarray(free(z, xbar, t, theta0)[1]).ravel()
            np.testing.assert_array_equal(flags, (np.abs(tau_free) > limit).astype(float))
            np.testing.assert_array_equal(tau, np.clip(tau_free, -limit, limit))
            flags_seen.add(tuple(flags))
    if limit is not None:
        assert len(flags_seen) >= 2, flags_seen  # saturated and free steps both covered


def test_init_sets_the_implicit_memory_to_zero():
    """NAME_init: z = [qM0; qdM0; theta0; vartheta0; delta = 0; s^ = 0] (discrete.initial_z)."""
    ctl = HostController(package("imp_init"), "imp_init")
    assert ctl.init() == 0
    c = controller()
    want = discrete.initial_z(c, random_theta0(c.config, export.DEFAULT_SEED), "implicit")
    np.testing.assert_array_equal(ctl.z(), want)


@pytest.mark.parametrize("precision", ["double", "float"])
def test_effort_package_clamps_flags_counts_and_holds(precision):
    """A package with effort limits: tau within them, NAME_OK | NAME_SATURATED on exactly the
    steps where a joint was clamped, the per-joint counters of those steps, and in double
    the bits of discrete.discrete_step with the same limits (clamp and anti-windup); a
    clamped joint's theta and vartheta are the previous ones."""
    prefix = f"imp_eff_{precision[0]}"
    files = package(prefix, precision=precision, effort=EFFORT)
    assert f"#define {prefix.upper()}_EFFORT_CLAMP 1" in files[f"{prefix}.h"]
    ctl = HostController(files, prefix)
    assert ctl.init() == 0
    open_gate(ctl)
    ok, flag = (int(getattr(ctl.lib, f"{prefix.upper()}_{name}")) for name in ("OK", "SATURATED"))
    c = controller()
    n, n_th = c.n, c.n * c.n_theta
    theta0 = random_theta0(c.config, export.DEFAULT_SEED)
    rho = export.step_coupling(ARM, c, ExportOptions())
    step = discrete.discrete_step(c, TS, "implicit", np.array(EFFORT), rho)
    z = discrete.initial_z(c, theta0, "implicit")
    rng = np.random.default_rng(2)
    counts = np.zeros(n, dtype=int)
    held_joints = 0
    for k in range(40):
        xbar = z[: 2 * n] + rng.normal(0, 0.2, 2 * n)
        before = ctl.z()
        status, tau = ctl.step(None, xbar[:n], xbar[n:])
        z, tau_ref = (np.asarray(v).ravel() for v in step(z, xbar, k * TS, theta0))
        clamped = np.abs(tau) >= np.array(EFFORT) * (1 - 1e-7)
        assert np.all(np.abs(tau) <= np.array(EFFORT) * (1 + 1e-7))
        assert status == (ok | flag if clamped.any() else ok), (k, status, tau)
        counts += clamped
        if precision == "double":
            np.testing.assert_array_equal(tau, tau_ref)
            np.testing.assert_array_equal(ctl.z(), z)
        after = ctl.z()
        for i in np.flatnonzero(clamped):  # anti-windup: joint i's parameters held
            theta = slice(2 * n + i * c.n_theta, 2 * n + (i + 1) * c.n_theta)
            lower, upper = discrete.step_box(c)
            box = slice(i * c.n_theta, (i + 1) * c.n_theta)
            np.testing.assert_array_equal(
                after[theta], np.clip(before[theta], lower[box], upper[box]).astype(ctl.dtype))
            assert after[2 * n + n_th + i] == before[2 * n + n_th + i]
            held_joints += 1
        z = ctl.z() if precision == "float" else z  # float: follow the package's own state
    assert held_joints > 0 and ctl.saturated_counts() == counts.tolist()


def test_effort_package_compiles_warning_free(tmp_path):
    """The saturation path of the source (flags, counters, status) under the strict flags."""
    gcc = need("gcc")
    for precision in ("double", "float"):
        out = tmp_path / precision
        export.write_package(package("imp_warn", precision=precision, effort=EFFORT), out)
        sh(gcc, *CFLAGS, "-O2", "example_main.c", "imp_warn.c", "-lm", "-o", "ex", cwd=out)


def test_explicit_package_is_the_sampled_step():
    """--discretisation explicit: the package of before issue 11, the bits of
    export.sampled_step (z of 3n + n(2N+1) entries, no delta, no s^)."""
    files = package("imp_expl", discretisation="explicit")
    ctl = HostController(files, "imp_expl")
    assert ctl.init() == 0
    open_gate(ctl)
    c = controller()
    theta0 = random_theta0(c.config, export.DEFAULT_SEED)
    step = export.sampled_step(c, TS)
    z = export.initial_z(c, theta0)
    assert ctl.z().size == z.size == export.state_size(c)
    rng = np.random.default_rng(4)
    for k in range(20):
        xbar = z[: 2 * c.n] + rng.normal(0, 0.2, 2 * c.n)
        z, tau = (np.asarray(v).ravel() for v in step(z, xbar, k * TS, theta0))
        assert ctl.step(None, xbar[: c.n], xbar[c.n:])[1].tolist() == tau.tolist()
        np.testing.assert_array_equal(ctl.z(), z)


def header_number(files, prefix, macro):
    m = re.search(rf"#define {prefix.upper()}_{macro} (\S+)", files[f"{prefix}.h"])
    return float(m.group(1).rstrip("f"))


def test_coupling_constants_in_header_and_hash():
    """NAME_COUPLING = the arm's own design coupling (closed form of two joints along qM)
    x lag_factor (m + 2 delay + T_f / Ts, m = max(1, sliding time / Ts)); the hash changes
    with every constant of the step."""
    dyn = derive.derive_dynamics(ARM)
    c = controller()
    from_rk4 = discrete.design_coupling(c, dyn.H)
    plain = package("imp_c")
    assert header_number(plain, "imp_c", "COUPLING") == from_rk4  # deadbeat: m = 1
    assert header_number(plain, "imp_c", "DISTURBANCE_GAIN") == discrete.DISTURBANCE_GAIN
    lagged = package("imp_c", delay=1, velocity_filter=0.002)
    want = from_rk4 * (1 + 2 * 1 + 0.002 / TS)
    assert header_number(lagged, "imp_c", "COUPLING") == pytest.approx(want, rel=1e-15)
    noisy = package("imp_c", sliding_time=0.005)  # m = 0.005 / Ts samples
    assert header_number(noisy, "imp_c", "COUPLING") == pytest.approx(
        from_rk4 * 0.005 / TS, rel=1e-15)
    digests = {re.search(r'_CONFIG_SHA256 "(\w+)"', files["imp_c.h"]).group(1)
               for files in (plain, lagged, package("imp_c", effort=EFFORT),
                             package("imp_c", discretisation="explicit"))}
    assert len(digests) == 4
    explicit = package("imp_c", discretisation="explicit")["imp_c.h"]
    assert "_COUPLING" not in explicit and '_DISCRETISATION "explicit"' in explicit


@pytest.mark.parametrize("changes, option", [
    ({"discretisation": "trapezoidal"}, "--discretisation"),
    ({"effort": (10.0, 0.0)}, "--effort"),
    ({"effort": (10.0, float("inf"))}, "--effort"),
    ({"delay": -1}, "--delay"),
    ({"delay": 101}, "--delay"),
    ({"velocity_filter": -1e-3}, "--velocity-filter"),
    ({"vartheta_leak": -0.1}, "--vartheta-leak"),
    ({"vartheta_leak": float("nan")}, "--vartheta-leak"),
    ({"omega_min": (0.03, 0.0)}, "--omega-min"),
])
def test_bad_step_options_name_the_option(changes, option):
    with pytest.raises(ExportOptionsError, match=option):
        export.validate_options(ExportOptions(**changes))


@pytest.mark.parametrize("argv, option", [
    (["--effort", "10"], "--effort"),  # one limit for two joints
    (["--effort", "10", "0"], "--effort"),
    (["--delay", "-2"], "--delay"),
    (["--omega-min", "0.03"], "--omega-min"),  # one bound for two joints
    (["--omega-min", "0.03", "5"], "--omega-min"),  # above omega_max_2 = 0.25
])
def test_export_cli_bad_step_options_are_one_message(tmp_path, capsys, argv, option):
    assert main(["export-c", "paper_2link", "--out", str(tmp_path / "x"), *argv]) == 2
    err = capsys.readouterr().err.strip()
    assert option in err and len(err.splitlines()) == 1


def test_sampled_exported_with_effort_is_the_casadi_loop(tmp_path):
    """`rmfc sampled --controller exported --effort ..`: the C clamps and holds in its step
    (implicit), the same loop as the CasADi controller's, and no step counts as failed."""
    outs = {}
    for ctl in ("exported", "casadi"):
        out = tmp_path / ctl
        assert main(["sampled", "paper_2link", "--horizon", "0.3", "--controller", ctl,
                     "--effort", *map(str, EFFORT), "--plant-solver", "cvodes",
                     "--out", str(out)]) == 0
        outs[ctl] = np.loadtxt(out / "results.csv", delimiter=",", skiprows=1)
    a, b = outs["exported"], outs["casadi"]
    np.testing.assert_allclose(a[:, 1:], b[:, 1:], atol=1e-12)
    tau = a[:-1, 7:9]
    assert np.abs(tau).max(axis=0).tolist() == list(EFFORT)  # both joints clamped at times
    assert not a[:, -1].any()  # the status column: the saturation flag is no failure


def test_long_run_options_reach_the_exported_step(tmp_path):
    """--vartheta-leak and --omega-min (docs/discrete-rmfc.md, Long runs) change the exported
    C's adaptation as they change the CasADi step's: the two closed loops agree, and the
    leak alone moves the CasADi loop (so the agreement could not hold if the C ignored it)."""
    floor = ["--omega-min", "0.03", "0.125"]
    outs = {}
    for name, ctl, opts in (("c", "exported", ["--vartheta-leak", "0.3", *floor]),
                            ("v", "casadi", ["--vartheta-leak", "0.3", *floor]),
                            ("no_leak", "casadi", floor)):
        out = tmp_path / name
        assert main(["sampled", "paper_2link", "--horizon", "0.5", "--controller", ctl,
                     "--theta0", "random", "--plant-solver", "cvodes", "--out", str(out),
                     *opts]) == 0
        outs[name] = np.loadtxt(out / "results.csv", delimiter=",", skiprows=1)
    np.testing.assert_allclose(outs["c"][:, 1:], outs["v"][:, 1:], atol=1e-12)
    assert np.abs(outs["v"][:, 1:] - outs["no_leak"][:, 1:]).max() > 1e-6
