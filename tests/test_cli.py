"""Every `rmfc` command takes ARM the same way: a .toml file, a .urdf file, or a shipped name."""

from __future__ import annotations

from pathlib import Path

import pytest

import derive
from derive.urdf import arm_to_urdf
from rmfc_codegen.cli import main


def test_arm_path_resolves_shipped_names_and_keeps_paths(tmp_path: Path) -> None:
    assert derive.arm_path("paper_2link") == derive.arm.ARMS_DIR / "paper_2link.toml"
    own = tmp_path / "paper_2link"  # an existing path wins over a shipped name
    own.write_text("")
    assert derive.arm_path(own) == own
    assert derive.arm_path("no_such_arm") == Path("no_such_arm")


@pytest.mark.parametrize("form", ["shipped", "toml", "urdf"])
def test_export_c_takes_every_arm_form(form: str, tmp_path: Path,
                                       monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("RMFC_CACHE_DIR", str(tmp_path / "cache"))
    arm = derive.shipped_arm("planar_3link")
    spec = {"shipped": "planar_3link",
            "toml": str(derive.arm.ARMS_DIR / "planar_3link.toml"),
            "urdf": str(tmp_path / "planar_3link.urdf")}[form]
    if form == "urdf":
        Path(spec).write_text(arm_to_urdf(arm))
    out = tmp_path / "pkg"
    assert main(["export-c", spec, "--out", str(out), "--rule-base", "per-joint"]) == 0
    header = (out / "rmfc.h").read_text()
    assert "#define RMFC_N 3 " in header  # the arm that was named, with its 3 joints


def test_unknown_arm_is_one_message_naming_the_argument(capsys: pytest.CaptureFixture) -> None:
    assert main(["export-c", "no_such_arm", "--out", "unused"]) == 2
    err = capsys.readouterr().err
    assert "arm" in err and "no_such_arm" in err and "Traceback" not in err
