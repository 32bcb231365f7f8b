"""`rmfc paper`: the paper's four scenarios reproduce (spec Section 7), and the outputs have
the documented form. The four 20 s runs happen once, in a module fixture, with the default
(fastest) backend, at 1/4 ms, 64 times the converged default step (1/16 ms with
RMFC_LONG_RUN=1), to save the time: the tracking criteria hold with wide margins at every
step from 1 ms to 1/256 ms (docs/open-parameters.md, "Integration step"); the torque figures
do not (docs/step-study.md)."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

import derive
from rmfc_codegen import build, simulate
from rmfc_codegen.cli import main
from rmfc_codegen.experiments import metrics, presets, runner, step_study, writer

LONG_RUN = bool(os.environ.get("RMFC_LONG_RUN"))
# The fixture's step: 1/4 ms in the default suite, 1/16 ms with RMFC_LONG_RUN=1. Measured at
# seed 0: every 10-20 s RMS at 1/4 ms is below 0.033 rad (the test's bound 0.1), those above
# 1 mrad within 1 % of 1/16 ms's, and every 2-10 s pair is ordered as at 1/16 ms.
TEST_STEP = 6.25e-5 if LONG_RUN else 2.5e-4


@pytest.fixture(scope="module")
def paper_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("paper")
    results = runner.run_all(presets.paper_experiments(step=TEST_STEP))
    writer.write_results(out, results, presets.describe(results[0].experiment))
    return out, {r.summary["scenario"]: r.summary for r in results}


def test_all_scenarios_track_after_10_s(paper_run):
    _, by_name = paper_run
    assert set(by_name) == set(presets.SCENARIOS)
    for name, s in by_name.items():
        assert all(v < 0.1 for v in s["rms"]["10-20"]), (name, s["rms"])
        assert s["theta_in_box"], name
        assert min(s["min_ghat"]) > 0, name


@pytest.mark.parametrize("kind", ["clean", "noise"])
def test_nominal_model_converges_faster(paper_run, kind):
    _, by_name = paper_run
    nominal = by_name[f"nominal-{kind}"]["rms"]["2-10"]
    random = by_name[f"random-{kind}"]["rms"]["2-10"]
    assert all(a < b for a, b in zip(nominal, random, strict=True)), (nominal, random)


def test_summary_json_schema(paper_run):
    out, _ = paper_run
    data = json.loads((out / "summary.json").read_text())
    assert [d["scenario"] for d in data] == list(presets.SCENARIOS)
    for d in data:
        assert set(d) == {"scenario", "rms", "max_abs", "max_tau", "min_ghat", "theta_in_box"}
        for key in ("rms", "max_abs"):
            assert set(d[key]) == {"0-2", "2-10", "10-20"}
            for v in d[key].values():
                assert len(v) == 2 and all(isinstance(x, float) and x >= 0 for x in v)
        assert len(d["max_tau"]) == 2 and len(d["min_ghat"]) == 2
        assert isinstance(d["theta_in_box"], bool)
    meta = json.loads((out / "run.json").read_text())
    assert meta["step"] == TEST_STEP and meta["horizon"] == 20.0
    assert meta["scenarios"]["nominal-clean"]["fit"]["success"] is True


def test_results_and_figures_written(paper_run):
    out, _ = paper_run
    for name in presets.SCENARIOS:
        with np.load(out / name / "results.npz") as z:
            for key in ("t", "q", "qd", "qM", "qdM", "tau", "vartheta", "theta0", "theta_final"):
                assert key in z.files
            assert z["t"][0] == 0.0 and z["t"][-1] == pytest.approx(20.0)
            assert z["q"].shape == (len(z["t"]), 2) and z["theta0"].shape == (2502,)
            assert np.array_equal(z["q"][0], z["qM"][0])  # q(0) = qM(0)
            # tau over each output period from every step: what an actuator sees
            lo, mean, hi = z["tau_min"], z["tau_mean"], z["tau_max"]
            assert mean.shape == (len(z["t"]) - 1, 2) and lo.shape == hi.shape == mean.shape
            assert np.all(lo <= mean) and np.all(mean <= hi)
            assert np.all(lo <= z["tau"][:-1]) and np.all(z["tau"][:-1] <= hi)
            assert z["tau_tv"].shape == (2,) and np.all(z["tau_tv"] > 0)
    for fig in ("fig5_reference.png", "fig6_tracking_clean.png", "fig7_tracking_noise.png"):
        data = (out / fig).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000


def test_same_seed_same_arrays_other_seed_differs():
    def run(seed):
        r = runner.run(presets.paper_experiments(("nominal-noise",), horizon=0.25, seed=seed)[0])
        return r.trajectory, r.theta0

    (a, th_a), (b, th_b), (c, th_c) = run(3), run(3), run(4)
    assert np.array_equal(th_a, th_b) and np.array_equal(a.q, b.q)
    assert np.array_equal(a.tau, b.tau)
    assert not np.array_equal(th_a, th_c) and not np.array_equal(a.q, c.q)


def test_cli_rejects_bad_input(capsys):
    assert main(["paper", "--out", "unused", "--step", "3e-4", "--horizon", "1"]) == 2
    assert "whole multiple" in capsys.readouterr().err
    assert main(["paper", "--out", "unused", "--seed", "-1"]) == 2
    assert "--seed" in capsys.readouterr().err


def test_window_stats_on_a_known_signal():
    t = np.linspace(0.0, 20.0, 20001)
    err = np.stack([np.where(t < 2, 3.0, 1.0), np.where(t >= 10, -2.0, 0.0)], axis=1)
    rms, peak = metrics.window_stats(t, err)
    assert rms["0-2"] == [3.0, 0.0] and rms["2-10"] == [1.0, 0.0]
    assert rms["10-20"] == [1.0, 2.0] and peak["10-20"] == [1.0, 2.0]
    short = metrics.window_stats(t[:2001], err[:2001])[0]  # a 2 s run never gets into 2-10 s
    assert short["2-10"] is None and short["10-20"] is None


def _one_ulp_growth(step: float, horizon: float) -> float:
    """max |q difference| over `horizon` between the random-clean run from x0 and from x0
    with q1 moved by one ulp (driver backend)."""
    experiment = presets.paper_experiments(("random-clean",))[0]
    config = experiment.config
    real = derive.derive_dynamics(experiment.plant)
    theta0, _ = runner.initial_theta(experiment, None)
    cl = build.build_closed_loop(config, real)
    x0 = np.asarray(build.initial_state(cl, theta0), dtype=float)
    x1 = x0.copy()
    x1[0] = np.nextafter(x1[0], np.inf)
    runs = [simulate.simulate(cl, x, horizon, step, theta0=theta0, backend="driver",
                              output_every=64, progress=False).q for x in (x0, x1)]
    return float(np.max(np.abs(np.asarray(runs[0]) - np.asarray(runs[1]))))


def test_rk4_fast_step_keeps_rk4_from_amplifying_rounding():
    """At RK4's fast step (presets.RK4_FAST_STEP, the campaigns'), one ulp in q1(0) stays at
    rounding level over 2 s of the benchmark's scenario; at twice the step RK4 leaves its
    stability region in the tanh layer (near t = 1.3 s) and the ulp grows by more than seven
    orders of magnitude. (RK4's converged step is 4 times smaller.)"""
    assert _one_ulp_growth(presets.RK4_FAST_STEP, 2.0) < 1e-12
    assert _one_ulp_growth(2 * presets.RK4_FAST_STEP, 2.0) > 1e-9
    assert presets.RK4_CONVERGED_STEP < presets.RK4_FAST_STEP


def test_relative_change_on_known_numbers():
    assert step_study.relative_change([1.0, 2.0], [1.0, 2.0]) == 0.0
    assert step_study.relative_change([1.1, 2.0], [1.0, 2.5]) == pytest.approx(0.2)
    assert step_study.relative_change([0.0], [0.0]) == 0.0


def test_halving_the_default_step_changes_no_figure_by_one_percent():
    """The converged default (presets.CONVERGED_METHOD at CONVERGED_STEP) over 0-0.5 s of
    random-clean: halving the step changes the RMS, max |tau| and tau's total variation,
    both over every step, by < 1 % (docs/step-study.md: all four scenarios over 4 s). RK4 at
    the same 1/64 ms fails it over 0-0.5 s of nominal-clean (max |tau| of joint 2 changes
    4.9 %, the variation 8 %)."""
    runs = step_study.run_study(("random-clean",), horizon=0.5, halvings=1)
    assert [r.step for r in runs] == [presets.CONVERGED_STEP, presets.CONVERGED_STEP / 2]
    changes = step_study.change_rows(runs)
    assert {key for _, key, _, _ in changes} == {"rms 0-2", "max_tau", "tv_tau"}
    assert all(c < step_study.STUDY_TOLERANCE for *_, c in changes), changes
    old = step_study.run_study(("nominal-clean",), step=presets.RK4_FAST_STEP, method="rk4",
                               horizon=0.5, halvings=1)
    worst = {key: c for _, key, _, c in step_study.change_rows(old)}
    assert worst["max_tau"] > 0.03 and worst["tv_tau"] > 0.05, worst


def test_parallel_scenarios_give_the_serial_bytes(tmp_path):
    """`rmfc paper --jobs 2` runs the scenarios in worker processes: the same arrays, bit for
    bit, and the same summary as `rmfc paper --jobs 1`, each a fresh command as a user runs
    it (a fresh interpreter: this test process has been through every other test)."""
    outs = {}
    for jobs in (1, 2):
        out = tmp_path / f"jobs{jobs}"
        subprocess.run([sys.executable, "-m", "rmfc_codegen.cli", "paper", "--out", str(out),
                        "--scenario", "nominal-noise", "--scenario", "random-clean",
                        "--horizon", "0.1", "--step", str(presets.RK4_FAST_STEP),
                        "--method", "rk4", "--jobs", str(jobs), "--quiet"],
                       check=True, capture_output=True, timeout=600)
        outs[jobs] = out
    summary = [json.loads((outs[j] / "summary.json").read_text()) for j in (1, 2)]
    assert summary[0] == summary[1]
    assert [s["scenario"] for s in summary[1]] == ["nominal-noise", "random-clean"]
    for name in ("nominal-noise", "random-clean"):
        with np.load(outs[1] / name / "results.npz") as a, \
                np.load(outs[2] / name / "results.npz") as b:
            assert a.files == b.files
            for key in a.files:
                assert np.array_equal(a[key], b[key]), (name, key)
