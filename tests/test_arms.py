"""Arbitrary arms (rmfc_codegen/design, experiments.setup and the runner): defaults,
validation, the grid's refusal, closed-loop convergence for n = 1, n = 3 and the paper arm
with per-joint rules, the 6-DOF example, and `rmfc generate` / `rmfc simulate` (TOML and URDF)."""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

import derive
from derive.urdf import arm_to_urdf
from rmfc_codegen import build, design, simulate
from rmfc_codegen.cli import main
from rmfc_codegen.config import paper_config
from rmfc_codegen.experiments import metrics, presets, runner
from rmfc_codegen.experiments import setup as arm_setup
from tests.test_compile import quick_build

ROOT = Path(__file__).resolve().parents[1]
PENDULUM = """name = "pendulum"
kind = "planar"
gravity = [0.0, -9.81, 0.0]

[[links]]
length = 0.5
mass = 1.5
com = [0.3, 0.0]
inertia = 0.02
"""


def backend() -> str:
    """The compiled driver when it is registered (fast), else the CasADi VM."""
    return "driver" if "driver" in simulate.BACKENDS else "vm"


@pytest.fixture(scope="module")
def pendulum_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("arms") / "pendulum.toml"
    path.write_text(PENDULUM)
    return path


def converges(traj: simulate.Trajectory) -> bool:
    first, last = metrics.convergence(traj)
    return bool(np.all(last < 0.5 * first))


# --- defaults and validation ------------------------------------------------------------------


def test_joint_ranges_defaults_and_limits() -> None:
    r = design.joint_ranges(("revolute", "prismatic", "revolute"), [None, None, (-1.0, 2.0)])
    assert r == (design.DEFAULT_REVOLUTE_RANGE, design.DEFAULT_PRISMATIC_RANGE, (-1.0, 2.0))
    with pytest.raises(design.ArmSetupError, match="joint 1: limits"):
        design.joint_ranges(("revolute",), [(1.0, -1.0)])


def test_default_reference_fits_the_ranges() -> None:
    ranges = ((-0.5, 0.5), (-math.pi, math.pi), (-0.1, 0.2))
    ref = design.default_reference(ranges, ("revolute", "revolute", "prismatic"))
    assert all(v < 0 for v in ref.l1 + ref.l2)
    path = design.reference_path(ref)
    design.check_reference(path, ranges)  # no error: inside every range
    swing = np.abs(path.qM[len(path.t) // 2:]).max(axis=0)  # steady state
    assert swing[1] == pytest.approx(design.MAX_EXCURSION, rel=0.05)
    assert swing[0] == pytest.approx(design.REFERENCE_FRACTION * 0.5, rel=0.05)
    assert swing[2] < 0.1
    # A prismatic joint with a huge range (URDF limits of +-1e6 m) still gets a short stroke.
    big = design.reference_path(design.default_reference(((-1e6, 1e6),), ("prismatic",)))
    assert np.abs(big.qM).max() <= 1.2 * design.MAX_STROKE


def test_reference_file_overrides_and_errors(tmp_path: Path) -> None:
    base = design.default_reference(((-3.0, 3.0),) * 2, ("revolute",) * 2)
    good = tmp_path / "ref.toml"
    good.write_text("amplitude = 2.0\nl1 = [-2.0, -9.0]\n")
    ref = design.read_reference_file(good, base)
    assert ref.amplitude == (2.0, 2.0) and ref.l1 == (-2.0, -9.0) and ref.l2 == base.l2
    cases = {
        "l2 = [-1.0, 0.5]\n": 'field "l2"[1] = 0.5 must be < 0',
        "q0 = [0.0, 0.0, 0.0]\n": 'field "q0" must be a number or a list of n = 2 numbers',
        "speed = 3\n": 'unknown field "speed"',
        'phase = ["a", 1]\n': 'field "phase"[0] must be a finite number',
        "frequency = -1\n": 'field "frequency"[0] = -1.0 must be >= 0',
        "l1 = [": "not a readable TOML file",
    }
    for text, message in cases.items():
        bad = tmp_path / "bad.toml"
        bad.write_text(text)
        with pytest.raises(design.ArmSetupError) as info:
            design.read_reference_file(bad, base)
        assert message in str(info.value) and str(bad) in str(info.value)


def test_reference_leaving_the_range_is_refused() -> None:
    ref = design.default_reference(((-1.0, 1.0),), ("revolute",))
    path = design.reference_path(replace(ref, amplitude=(40.0,)))
    with pytest.raises(design.ArmSetupError, match=r"joint 1's reference q_M sweeps .* outside "
                                                 r"its range \[-1, 1\]"):
        design.check_reference(path, ((-1.0, 1.0),))


def test_labels_cross_at_one_half() -> None:
    lab = design.spread_labels(2.0, 5)
    m = np.asarray(lab.centres)
    assert m[0] == -2.0 and m[-1] == 2.0
    mid = (m[0] + m[1]) / 2
    assert math.exp(-((mid - m[0]) ** 2) / lab.widths[0]) == pytest.approx(0.5)


def test_full_grid_beyond_three_joints_is_refused() -> None:
    with pytest.raises(design.ArmSetupError) as info:
        design.check_rule_base("grid", 6, 5)
    text = str(info.value)
    assert "N = K^(2n) = 244,140,625" in text and "--rule-base per-joint" in text
    design.check_rule_base("grid", 3, 5)  # 15 625 rules: allowed
    assert design.rules_per_joint("per-joint", 6, 5) == 25


def test_open_parameter_recipe_reproduces_the_spec_values_for_the_paper_arm() -> None:
    # Spec Section 4 lists what worked for the paper arm (grid): omega_max ~ (0.1, 0.4),
    # vartheta0 ~ (8, 20), d0 ~ (1.0, 0.3). The recipe computes them from the nominal model.
    config = paper_config()
    nominal = derive.derive_dynamics(derive.paper_arm(nominal=True))
    path = design.reference_path(config.reference)
    facts = design.path_facts(nominal, path, config.disturbance)
    ad = design.default_adaptation(config, path, facts, config.noise)
    assert np.allclose(ad.omega_max, (0.1, 0.4), rtol=0.15)
    assert np.allclose(ad.vartheta0, (8.0, 20.0), rtol=0.1)
    assert np.allclose(ad.d0, (1.0, 0.3), rtol=0.05)
    assert all(lo > ad.eps_theta for lo in ad.omega_min)


# --- closed-loop convergence --------------------------------------------------------------


def _run(setup: arm_setup.ArmSetup, horizon: float, theta0: str = "nominal") -> simulate.Trajectory:
    result = runner.run(presets.arm_experiment(setup, horizon=horizon, backend=backend(),
                                               theta0=theta0, offset=0.3))
    assert result.summary["finite"]
    assert result.summary["theta_in_box"], result.trajectory.box_violation_max
    return result.trajectory


def test_single_joint_converges(pendulum_file: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    quick_build(monkeypatch)  # a 4 s run: the build is most of the time
    setup = arm_setup.setup_arm(pendulum_file, labels=3)
    assert setup.config.n == 1 and setup.config.rule_base == "per-joint"
    assert converges(_run(setup, 4.0))


def test_planar_three_link_per_joint_converges() -> None:
    setup = arm_setup.setup_arm(derive.arm.ARMS_DIR / "planar_3link.toml", labels=3)
    traj = _run(setup, 4.0)
    assert converges(traj)


def test_paper_arm_per_joint_converges(monkeypatch: pytest.MonkeyPatch) -> None:
    quick_build(monkeypatch)
    config = design.paper_arm_config("per-joint")
    real = derive.derive_dynamics(derive.paper_arm())
    cl = build.build_closed_loop(config, real)
    theta0 = design.random_theta0_in_box(config, seed=0)
    x0 = build.initial_state(cl, theta0, q0=np.asarray(config.reference.q0) + 0.3)
    step = design.default_step(config, design.reference_path(config.reference))
    traj = simulate.simulate(cl, x0, 6.0, step, theta0=theta0, backend=backend(),
                             output_every=8, progress=False)
    assert traj.box_violation_max <= config.adaptation.eps_theta
    assert converges(traj)


def test_spatial_six_dof_example_runs_to_its_end(monkeypatch: pytest.MonkeyPatch) -> None:
    quick_build(monkeypatch)
    import importlib.util

    spec = importlib.util.spec_from_file_location("spatial_6dof",
                                                  ROOT / "examples" / "spatial_6dof.py")
    example = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(example)
    setup, result = example.run(horizon=1.0, labels=3, backend=backend())
    assert setup.config.n == 6 and setup.config.disturbance.enabled
    traj = result.trajectory
    assert traj.t[-1] == pytest.approx(1.0)
    for key in ("q", "qd", "tau", "ghat", "vartheta"):
        assert np.all(np.isfinite(getattr(traj, key))), key


# --- the commands -------------------------------------------------------------------------


def test_generate_command_prints_what_it_made(capsys: pytest.CaptureFixture, tmp_path: Path
                                              ) -> None:
    assert main(["generate", "planar_3link", "--labels", "3", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "n = 3" in out and "N = 9 rules per joint" in out and "closed-loop states" in out
    report = json.loads((tmp_path / "generate.json").read_text())["report"]
    assert report["states"] == 4 * 3 + 3 * (2 * 9 + 1) + 3
    assert (tmp_path / "planar_3link.c").stat().st_size == report["c_bytes"]


def test_grid_refusal_through_the_cli(capsys: pytest.CaptureFixture) -> None:
    assert main(["generate", "ur5_like", "--rule-base", "grid"]) == 2
    err = capsys.readouterr().err
    assert "rmfc generate:" in err and "244,140,625" in err and "Traceback" not in err


def test_simulate_command_on_a_urdf_writes_paper_outputs(capsys: pytest.CaptureFixture,
                                                         tmp_path: Path,
                                                         monkeypatch: pytest.MonkeyPatch) -> None:
    quick_build(monkeypatch)  # the three-joint ETD2 build is most of a 0.5 s run's time
    urdf = tmp_path / "planar.urdf"
    urdf.write_text(arm_to_urdf(derive.shipped_arm("planar_3link"),
                                limits=[(-2.0, 2.0)] * 3))
    out = tmp_path / "run"
    code = main(["simulate", str(urdf), "--labels", "3", "--horizon", "0.5", "--quiet",
                 "--out", str(out), "--backend", backend()])
    assert code == 0
    text = capsys.readouterr().out
    # the first window labelled by the part of it the 0.5 s run covers (issue 15)
    assert "rms 0-0.5 s" in text and "within eps_theta of their box: yes" in text
    summary = json.loads((out / "summary.json").read_text())
    assert summary[0]["scenario"] == "nominal-clean"
    data = np.load(out / "nominal-clean" / "results.npz")
    assert data["q"].shape[1] == 3 and np.isclose(data["t"][-1], 0.5)
    # the limits used (issue 12): position use of the URDF's [-2, 2] range from the stored
    # trajectory; arm_to_urdf writes no effort or velocity where the arm has none (UNLIMITED)
    use = summary[0]["limit_use"]
    assert use["range"] == pytest.approx(list(np.abs(data["q"]).max(axis=0) / 2.0))
    assert use["range_margin"] == pytest.approx(list(2.0 - np.abs(data["q"]).max(axis=0)))
    assert use["in_range"] == [True] * 3
    assert use["velocity"] == pytest.approx(list(np.abs(data["qd"]).max(axis=0) / 1e6))
    for name in ("fig5_reference.png", "fig6_tracking_clean.png", "joints.png", "run.json"):
        assert (out / name).is_file()


def test_simulate_command_reports_bad_reference(capsys: pytest.CaptureFixture, tmp_path: Path
                                                ) -> None:
    ref = tmp_path / "ref.toml"
    ref.write_text("l1 = 1.0\n")
    assert main(["simulate", "planar_3link", "--reference", str(ref), "--out",
                 str(tmp_path / "x")]) == 2
    assert 'field "l1"[0] = 1.0 must be < 0' in capsys.readouterr().err


def test_reference_path_is_the_closed_form_of_eq_3() -> None:
    """qM of the linear reference model (eq. 3) from q0, qd0 under v = V sin(w t + phase):
    the particular solution Im(V e^{i(w t + phase)} / (l1 + i w l2 + w^2) * -1) plus the
    homogeneous one by the eigenvalues of [[0, 1], [l1, l2]] (distinct here), against
    `reference_path`'s RK4 at 1 ms substeps (its documented accuracy, ~1e-10)."""
    ref = design.default_reference(((-2.0, 2.0), (-1.0, 3.0)), ("revolute", "revolute"))
    ref = replace(ref, q0=(0.3, -0.2), qd0=(0.1, 0.4))
    path = design.reference_path(ref, horizon=5.0)
    for i in range(2):
        l1, l2, amp = ref.l1[i], ref.l2[i], ref.amplitude[i]
        w, ph = ref.frequency[i], ref.phase[i]
        c = amp / (-(w**2) - l1 - 1j * w * l2)  # q_p = Im(c e^{i(w t + ph)})
        qp0, qdp0 = (c * np.exp(1j * ph)).imag, (1j * w * c * np.exp(1j * ph)).imag
        lam = np.roots([1.0, -l2, -l1])  # s^2 - l2 s - l1 = 0
        coef = np.linalg.solve(np.array([[1, 1], lam]), [ref.q0[i] - qp0, ref.qd0[i] - qdp0])
        t = path.t
        exact = ((coef[None, :] * np.exp(np.outer(t, lam))).sum(axis=1)
                 + (c * np.exp(1j * (w * t + ph))).imag).real
        np.testing.assert_allclose(path.qM[:, i], exact, atol=1e-9)
