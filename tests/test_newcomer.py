"""Issue 15, the newcomer's path: outputs that never lose work or replace a user's files, one
message instead of a traceback, size guards, and figures and tables that say what they show.
Each test asserts a property the code before the issue failed."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

import derive
from rmfc_codegen import backends
from rmfc_codegen.cli import build_parser, common, main
from rmfc_codegen.experiments import figures, presets, runner, writer

SINGULAR_ARM = """name = "singular"
kind = "planar"
gravity = [0.0, -9.81, 0.0]

[[links]]
length = 1.0
mass = 1.0
com = [0.5, 0.0]
inertia = 0.1

[[links]]
name = "tip"
joint_name = "wrist"
length = 1.0
mass = 1.0
com = [0.0, 0.0]  # on its joint axis, and no inertia: joint 2 moves nothing
inertia = 0.0
"""


def _one_line(err: str) -> None:
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err


# --- 1. outputs -----------------------------------------------------------------------------


def test_bad_out_fails_before_any_work(capsys: pytest.CaptureFixture,
                                       monkeypatch: pytest.MonkeyPatch) -> None:
    def no_run(*args: object, **kwargs: object) -> None:
        raise AssertionError("the simulation started before the output folder was checked")

    monkeypatch.setattr(runner, "run_all", no_run)
    monkeypatch.setattr(runner, "run", no_run)
    assert main(["paper", "--out", "/proc/x", "--scenario", "nominal-clean"]) == 2
    err = capsys.readouterr().err
    _one_line(err)
    assert "--out /proc/x" in err


@pytest.mark.parametrize("argv", [
    ["paper", "--scenario", "nominal-clean"],
    ["simulate", "paper_2link"],
    ["export-c", "paper_2link"],
    ["generate", "paper_2link"],
    ["sampled", "paper_2link"],
])
def test_out_naming_an_existing_file_is_one_message(argv: list[str], tmp_path: Path,
                                                    capsys: pytest.CaptureFixture) -> None:
    target = tmp_path / "file"
    target.write_bytes(b"mine\x00")
    assert main([*argv, "--out", str(target)]) == 2
    _one_line(capsys.readouterr().err)
    assert target.read_bytes() == b"mine\x00"


def test_export_c_never_replaces_a_users_files_unasked(tmp_path: Path,
                                                       capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "pkg"
    out.mkdir()
    for name in ("README.md", "Makefile", "rmfc.h"):
        (out / name).write_text(f"the user's own {name}\n")
    assert main(["export-c", "paper_2link", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    _one_line(err)
    assert "README.md" in err and "--force" in err
    for name in ("README.md", "Makefile", "rmfc.h"):
        assert (out / name).read_text() == f"the user's own {name}\n"
    assert not (out / "rmfc.c").exists()
    # asked: replaced; and a re-run into its own folder needs no --force
    assert main(["export-c", "paper_2link", "--out", str(out), "--force"]) == 0
    assert "the user's own" not in (out / "README.md").read_text()
    assert main(["export-c", "paper_2link", "--out", str(out)]) == 0
    manifest = json.loads((out / common.MANIFEST).read_text())
    assert "rmfc.c" in manifest["commands"]["export-c"]


def test_claim_removes_what_the_earlier_run_wrote_and_keeps_the_rest(tmp_path: Path) -> None:
    """A reused folder never mixes runs: files of the earlier run of the same command that
    this run does not write are removed; other files stay; another command's are refused."""
    claim = common.claim_output_dir(tmp_path, "paper", ["a/results.npz", "b/results.npz",
                                                       "summary.json"])
    for name in ("a/results.npz", "b/results.npz", "summary.json"):
        (tmp_path / name).parent.mkdir(exist_ok=True)
        (tmp_path / name).write_text("old")
    claim.commit([tmp_path / n for n in ("a/results.npz", "b/results.npz", "summary.json")])
    (tmp_path / "notes.txt").write_text("mine")
    again = common.claim_output_dir(tmp_path, "paper", ["a/results.npz", "summary.json"])
    (tmp_path / "a/results.npz").write_text("new")
    again.commit([tmp_path / "a/results.npz", tmp_path / "summary.json"])
    assert not (tmp_path / "b").exists()  # the stale run is gone, folder and all
    assert (tmp_path / "notes.txt").read_text() == "mine"
    with pytest.raises(common.UserError, match="summary.json"):
        common.claim_output_dir(tmp_path, "simulate", ["summary.json"])


def test_forced_paper_run_into_an_unmanaged_result_folder_does_not_mix(tmp_path: Path) -> None:
    """The issue's case: an old 4-scenario folder (no manifest), then a 1-scenario run."""
    for s in presets.SCENARIOS:
        (tmp_path / s).mkdir()
        (tmp_path / s / "results.npz").write_text("old")
    (tmp_path / "fig7_tracking_noise.png").write_text("old")
    planned = writer.planned_files(["nominal-clean"])
    with pytest.raises(common.UserError):
        common.claim_output_dir(tmp_path, "paper", planned)
    claim = common.claim_output_dir(tmp_path, "paper", planned, force=True,
                                    owned=writer.planned_files(presets.SCENARIOS))
    claim.commit([tmp_path / "nominal-clean/results.npz"])
    assert sorted(p.name for p in tmp_path.iterdir()) == [common.MANIFEST, "nominal-clean"]


def test_simulate_rerun_into_its_own_folder_replaces_the_earlier_run(
        tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "run"
    base = ["simulate", "paper_2link", "--horizon", "0.2", "--quiet", "--out", str(out)]
    assert main(base) == 0
    assert (out / "nominal-clean" / "results.npz").is_file()
    assert main([*base, "--theta0", "random"]) == 0
    assert not (out / "nominal-clean").exists()
    assert (out / "random-clean" / "results.npz").is_file()
    meta = json.loads((out / "run.json").read_text())
    assert meta["model"] == meta["plant"] == "paper_2link"  # what ran, not "...nominal..."
    assert "Traceback" not in capsys.readouterr().err


def test_writes_are_atomic(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """An interruption while writing leaves neither a half-written file nor a temporary."""
    path = tmp_path / "results.npz"
    path.write_bytes(b"earlier, whole")

    def interrupted(*_: object) -> None:
        raise KeyboardInterrupt

    monkeypatch.setattr(os, "replace", interrupted)
    with pytest.raises(KeyboardInterrupt):
        writer.write_npz(path, {"q": np.zeros((1000, 2))})
    assert path.read_bytes() == b"earlier, whole"
    assert [p.name for p in tmp_path.iterdir()] == ["results.npz"]


# --- 2. a message, not a traceback ----------------------------------------------------------


@pytest.mark.parametrize("argv", [
    ["paper", "--horizon", "1e9"],
    ["simulate", "paper_2link", "--horizon", "1e9"],
    ["simulate", "paper_2link", "--seed", "-1"],
    ["paper", "--step", "-1e-5"],
    ["simulate", "paper_2link", "--offset", "1e6"],
])
def test_bad_values_are_one_message(argv: list[str], tmp_path: Path,
                                    capsys: pytest.CaptureFixture) -> None:
    assert main([*argv, "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    _one_line(err)
    assert "expected one argument" not in err


def test_singular_mass_matrix_is_named_by_check_and_simulate(
        tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    arm = tmp_path / "singular.toml"
    arm.write_text(SINGULAR_ARM)
    assert main(["check", str(arm)]) == 2
    err = capsys.readouterr().err
    assert "link 2 (wrist)" in err and "singular" in err and "Traceback" not in err
    assert main(["simulate", str(arm), "--horizon", "0.2", "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    _one_line(err)
    assert "link 2 (wrist)" in err


def test_failing_compiler_is_one_message(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                         capsys: pytest.CaptureFixture) -> None:
    monkeypatch.setenv("RMFC_CACHE_DIR", str(tmp_path / "cache"))  # nothing compiled yet
    monkeypatch.setenv("CC", "/bin/false")
    assert main(["generate", "paper_2link"]) == 1
    err = capsys.readouterr().err
    _one_line(err)
    assert "CC=/bin/false" in err


def test_no_compiler_says_it_falls_back(monkeypatch: pytest.MonkeyPatch,
                                        capsys: pytest.CaptureFixture) -> None:
    monkeypatch.setattr(runner.shutil, "which", lambda _: None)
    assert common.announce_backend(None) == "vm"
    assert "ten times slower" in capsys.readouterr().err
    assert common.announce_backend("driver") == "driver"
    assert capsys.readouterr().err == ""


def test_ctrl_c_is_one_line_and_exit_130(monkeypatch: pytest.MonkeyPatch, tmp_path: Path,
                                         capsys: pytest.CaptureFixture) -> None:
    def interrupted(*_: object, **__: object) -> None:
        raise KeyboardInterrupt

    monkeypatch.setattr(runner, "run_all", interrupted)
    assert main(["paper", "--out", str(tmp_path), "--scenario", "nominal-clean"]) == 130
    _one_line(capsys.readouterr().err)


# --- 3. size guards -------------------------------------------------------------------------


def _long_arm(tmp_path: Path, n: int) -> Path:
    text = 'name = "long"\nkind = "planar"\ngravity = [0.0, -9.81, 0.0]\n'
    text += '\n[[links]]\nlength = 0.1\nmass = 0.1\ncom = [0.05, 0.0]\ninertia = 0.001\n' * n
    path = tmp_path / "long.toml"
    path.write_text(text)
    return path


@pytest.mark.parametrize("command", ["check", "derive", "generate"])
def test_a_50_link_arm_is_refused_at_once(command: str, tmp_path: Path,
                                          capsys: pytest.CaptureFixture,
                                          monkeypatch: pytest.MonkeyPatch) -> None:
    def no_derivation(*args: object, **kwargs: object) -> None:
        raise AssertionError("the derivation started before the size guard")

    monkeypatch.setattr(derive, "derive_dynamics", no_derivation)
    assert main([command, str(_long_arm(tmp_path, 50))]) == 2
    err = capsys.readouterr().err
    assert "n = 50" in err and "min" in err and "Traceback" not in err


def test_too_many_labels_is_refused_with_the_alternative(capsys: pytest.CaptureFixture,
                                                          monkeypatch: pytest.MonkeyPatch
                                                          ) -> None:
    def no_derivation(*args: object, **kwargs: object) -> None:
        raise AssertionError("the derivation started before the size guard")

    monkeypatch.setattr(derive, "derive_dynamics", no_derivation)
    assert main(["generate", "paper_2link", "--labels", "100", "--rule-base", "grid"]) == 2
    err = capsys.readouterr().err
    _one_line(err)
    assert "100,000,000 rules" in err and "per-joint" in err


# --- 4. figures and tables ------------------------------------------------------------------


def _fake_result(name: str, n: int, horizon: float = 5.0, scale: float = 1.0) -> SimpleNamespace:
    t = np.linspace(0, horizon, 501)
    wave = np.sin(np.outer(t, np.arange(1, n + 1)))
    traj = SimpleNamespace(t=t, q=wave * (1 + scale * 1e-3), qM=wave, qd=wave, qdM=wave,
                           tau=50 * wave, ghat=0.5 + 0 * wave, vartheta=10 + 0 * wave)
    plant = SimpleNamespace(joint_types=("revolute",) * n)
    return SimpleNamespace(scenario=name, trajectory=traj,
                           experiment=SimpleNamespace(plant=plant))


def test_figures_have_torque_adaptation_and_per_panel_scales(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    saved = {}
    real_save = figures._save

    def keep(fig, path, dpi=120):  # record each figure's visible axes before it is closed
        saved[path.name] = [ax for ax in fig.axes if ax.get_visible()]
        return real_save(fig, path, dpi)

    monkeypatch.setattr(figures, "_save", keep)
    results = [_fake_result("random-clean", 6, scale=100.0), _fake_result("nominal-clean", 6)]
    written = figures.paper_figures(tmp_path, results)
    assert [p.name for p in written] == figures.figure_names(results)
    assert {"torque.png", "adaptation.png"} <= set(saved)
    assert len(saved["torque.png"]) == 6  # one panel per joint
    assert len(saved["adaptation.png"]) == 12  # ghat and vartheta per joint
    a, b = saved["fig6_tracking_clean.png"]
    assert a.get_ylim()[1] > 50 * b.get_ylim()[1]  # each error panel on its own scale
    assert "joints 1-6" in saved["fig5_reference.png"][0].get_title()


def test_a_single_run_has_no_empty_panel(tmp_path: Path, monkeypatch: pytest.MonkeyPatch
                                         ) -> None:
    saved = {}
    real_save = figures._save
    monkeypatch.setattr(figures, "_save", lambda fig, path, dpi=120: (
        saved.__setitem__(path.name, [ax for ax in fig.axes if ax.get_visible()]),
        real_save(fig, path, dpi))[1])
    figures.paper_figures(tmp_path, [_fake_result("nominal-clean", 3)])
    assert len(saved["fig6_tracking_clean.png"]) == 1
    assert "joints 1-3" in saved["fig5_reference.png"][0].get_title()


def test_tables_label_the_windows_a_run_covers_and_give_units() -> None:
    summary = {"scenario": "nominal-clean", "rms": {"0-2": [0.1, 0.2], "2-10": [0.1, 0.2],
                                                    "10-20": None},
               "max_tau": [1.0, 2.0], "min_ghat": [0.1, 0.2], "theta_in_box": True}
    table = writer.format_table([summary], horizon=5.0)
    assert "rms 2-5 s" in table and "rms 2-10 s" not in table
    assert "(rad)" in table and "(N m)" in table and "joint 1" in table
    joint = writer.format_joint_table(summary, np.zeros(2), np.zeros(2), horizon=5.0)
    assert "rms 2-5 s" in joint and "rad" in joint and "Nm" in joint
    assert "rms 2-10 s" in writer.format_table([summary], horizon=20.0)


def test_export_c_and_sampled_default_to_per_joint_and_help_shows_defaults(
        capsys: pytest.CaptureFixture) -> None:
    parser = build_parser()
    for argv in (["export-c", "ur5_like", "--out", "x"], ["sampled", "ur5_like"],
                 ["generate", "ur5_like"], ["simulate", "ur5_like"]):
        assert parser.parse_args(argv).rule_base == "per-joint", argv
    with pytest.raises(SystemExit):
        main(["export-c", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "(issue 4)" not in text
    assert "double (default)" in text and "per-joint (default" in text and "(default 0)" in text


# --- 5. install weight ----------------------------------------------------------------------


def test_urdf_reading_needs_no_mesh_library(tmp_path: Path) -> None:
    path = tmp_path / "ur5.urdf"
    path.write_text(derive.urdf.arm_to_urdf(derive.shipped_arm("ur5_like")))
    code = ("import sys, derive; arm = derive.load_urdf(sys.argv[1]); "
            "print(arm.n, sorted(m for m in ('yourdfpy', 'trimesh', 'lxml', 'scipy') "
            "if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code, str(path)], capture_output=True,
                         text=True, check=True).stdout.split(maxsplit=1)
    assert out == ["6", "[]\n"]


def test_default_install_has_no_urdf_stack() -> None:
    text = (Path(__file__).parents[1] / "pyproject.toml").read_text()
    deps = text.split("dependencies = [", 1)[1].split("]", 1)[0]
    assert "yourdfpy" not in deps and "trimesh" not in deps
    assert 'urdf-full = ["yourdfpy' in text


def test_the_exported_readmes_regenerate_command_runs(tmp_path: Path,
                                                     capsys: pytest.CaptureFixture) -> None:
    """The command the golden package's README and header print regenerates the package."""
    readme = (Path(__file__).resolve().parents[1] / "generated" / "rmfc_paper_double"
              / "README.md").read_text()
    line = next(x.strip() for x in readme.splitlines() if x.strip().startswith("rmfc export-c"))
    argv = line.split()[1:]
    argv[argv.index("DIR")] = str(tmp_path / "again")
    assert main(argv) == 0, capsys.readouterr().err
    again = (tmp_path / "again" / "rmfc_paper.c").read_text()
    golden = (Path(__file__).resolve().parents[1] / "generated" / "rmfc_paper_double"
              / "rmfc_paper.c").read_text()
    assert again == golden


def test_progress_bar_names_the_scenario(monkeypatch: pytest.MonkeyPatch) -> None:
    """The simulation's progress bar says which run it is, not only "simulate (driver)"."""
    seen: list[str] = []
    real = backends.tqdm

    def recording_tqdm(*args: object, **kwargs: object) -> object:
        seen.append(str(kwargs.get("desc")))
        return real(*args, **kwargs)

    monkeypatch.setattr(backends, "tqdm", recording_tqdm)
    experiment = presets.paper_experiments(("random-clean",), horizon=0.01,
                                           step=presets.RK4_FAST_STEP, backend="driver",
                                           method="rk4")[0]
    runner.run(experiment, progress=True)  # the paper's runs: rk4 with tau statistics
    assert seen and all(d.startswith("random-clean") for d in seen), seen
