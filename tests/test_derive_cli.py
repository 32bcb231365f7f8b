"""`rmfc check` and `rmfc derive` through rmfc_codegen.cli.main."""

from __future__ import annotations

import importlib.util

import numpy as np
import pytest

import derive
from rmfc_codegen.cli import main


@pytest.fixture(autouse=True)
def _cache_in_tmp(tmp_path, monkeypatch):
    monkeypatch.setenv("RMFC_CACHE_DIR", str(tmp_path / "cache"))


BAD = """\
kind = "planar"
gravity = [0.0, -9.81, 0.0]

[[links]]
name = "upper"
length = -1.0
mass = 0.0
com = [0.5, 0.0]
inertia = 0.2
"""


def test_check_valid_files(capsys):
    assert main(["check", "paper_2link", "ur5_like", str(derive.arm.ARMS_DIR /
                                                       "planar_3link.toml")]) == 0
    out = capsys.readouterr().out
    assert out.count(": ok (") == 3 and "n = 6" in out


def test_check_reports_every_problem_and_exits_2(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text(BAD)
    assert main(["check", "paper_2link", str(bad)]) == 2
    captured = capsys.readouterr()
    assert "paper_2link.toml: ok" in captured.out
    assert f"{bad}: 2 problems" in captured.err
    assert 'link 1 (\'upper\'): field "length" must be >= 0' in captured.err
    assert 'field "mass" must be > 0' in captured.err
    assert "Traceback" not in captured.err


def test_check_missing_file(tmp_path, capsys):
    assert main(["check", str(tmp_path / "nope.toml")]) == 2
    assert "file not found" in capsys.readouterr().err


def test_derive_summary_and_outputs(tmp_path, capsys):
    tex, py = tmp_path / "arm.tex", tmp_path / "arm.py"
    assert main(["derive", "paper_2link", "--latex", str(tex), "--python", str(py)]) == 0
    out = capsys.readouterr().out
    assert "n = 2" in out and "operations" in out and "CasADi instructions" in out
    assert " s " in out or " s," in out  # times are printed
    latex = tex.read_text()
    assert "\\begin{bmatrix}" in latex and "\\cos" in latex
    spec = importlib.util.spec_from_file_location("arm_model", py)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    dyn = derive.derive_dynamics(derive.paper_arm())
    q, qd, tau = np.array([0.2, 0.9]), np.array([-1.0, 0.5]), np.array([4.0, 1.0])
    assert np.array_equal(module.mass_matrix(q), dyn.mass_matrix(q))
    assert np.array_equal(module.forward_dynamics(q, qd, tau), dyn.forward_dynamics(q, qd, tau))
    # second run hits the cache
    assert main(["derive", "paper_2link"]) == 0
    assert "cache hit" in capsys.readouterr().out


def test_derive_large_arm_writes_program_latex(tmp_path, capsys):
    tex = tmp_path / "p3.tex"
    assert main(["derive", "planar_3link", "--no-cache", "--latex", str(tex)]) == 0
    assert "w_{0} &=" in tex.read_text()  # shared subexpressions listed, not inlined
    assert "derived" in capsys.readouterr().out


def test_derive_invalid_arm_exits_2_without_traceback(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text(BAD)
    assert main(["derive", str(bad)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("rmfc derive: ") and 'field "mass"' in err and str(bad) in err
    assert "Traceback" not in err


def test_derive_unwritable_output(tmp_path, capsys):
    assert main(["derive", "paper_2link", "--python", str(tmp_path / "no" / "x.py")]) == 2
    assert "cannot write" in capsys.readouterr().err
