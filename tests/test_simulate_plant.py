"""`rmfc simulate --plant/--payload/--mass-scale` (issue 11 item 3): the plant is not the
design model, and nothing of the plant reaches the controller."""

from __future__ import annotations

import json

import numpy as np
import pytest

from rmfc_codegen.cli import main

HORIZON = "0.1"


def _simulate(tmp_path, name: str, *extra: str) -> tuple[dict, np.lib.npyio.NpzFile]:
    out = tmp_path / name
    assert main(["simulate", *extra, "--horizon", HORIZON, "--quiet", "--out", str(out)]) == 0
    return (json.loads((out / "run.json").read_text()),
            np.load(out / "nominal-clean" / "results.npz"))


def test_payload_moves_the_plant_not_the_controller(tmp_path):
    run_a, a = _simulate(tmp_path, "a", "paper_2link", "--payload", "2")
    run_b, b = _simulate(tmp_path, "b", "paper_2link")
    assert run_a["perturbations"] == {"payload_kg": 2.0} and run_b["perturbations"] == {}
    # theta0 "nominal" is fitted on the design model: the payload cannot change it
    np.testing.assert_array_equal(a["theta0"], b["theta0"])
    np.testing.assert_array_equal(a["qM"], b["qM"])
    # ... but the arm it drives is heavier, so the same controller tracks differently
    assert np.abs(a["q"] - b["q"]).max() > 1e-3


def test_paper_nominal_model_defaults_to_the_real_arm(tmp_path):
    run_d, d = _simulate(tmp_path, "d", "paper_2link_nominal")
    run_p, p = _simulate(tmp_path, "p", "paper_2link_nominal", "--plant", "paper_2link")
    assert run_d["model"] == "paper_2link_nominal" and run_d["plant"] == "paper_2link"
    np.testing.assert_array_equal(d["q"], p["q"])


@pytest.mark.parametrize("extra, message", [
    (["--payload", "-1"], "--payload"),
    (["--mass-scale", "0"], "--mass-scale"),
    (["--plant", "ur5_like"], "--plant: 6 joints"),
])
def test_bad_plant_options_exit_2(tmp_path, capsys, extra, message):
    code = main(["simulate", "paper_2link", *extra, "--out", str(tmp_path / "x")])
    err = capsys.readouterr().err
    assert code == 2 and message in err and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1
