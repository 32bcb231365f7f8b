"""Issue 11's acceptance (section 5), on the exported C step in its C loop (the controller as
it runs on a robot; RK4 plant, 8 steps a period): the paper's four scenarios, model
paper_2link_nominal, plant paper_2link, 20 s, seed 0. The fast form checks the torque's
total variation in random-noise at 1 kHz (the scenario closest to the bound: 15 / 16 times
below explicit, the others 35 to 3 500 times); RMFC_LONG_RUN=1 runs the rest: all four
scenarios, 500 Hz and 250 Hz, and the 10-20 s RMS against twice the continuous converged
run's (`rmfc paper`'s default) or 0.01 rad. README "Digital RMFC" has the full
table (CasADi controller, CVODES plant: `python examples/digital_rmfc.py`)."""

from __future__ import annotations

import functools
import os

import numpy as np
import pytest

import derive
from rmfc_codegen.experiments import presets, runner

SCENARIOS = ("random-clean", "random-noise", "nominal-clean", "nominal-noise")
LONG = bool(os.environ.get("RMFC_LONG_RUN"))
TV_RATIO = 10.0  # the issue: tau_tv_per_s at least 10 times lower than explicit at 1 kHz
RMS_FLOOR = 0.01  # rad: "at most twice the continuous-time figure ... or 0.01 rad"


@functools.cache
def sampled(scenario: str, rate: int, scheme: str) -> dict:
    theta0, noise = scenario.split("-")
    e = presets.sampled_experiment(
        derive.paper_arm(nominal=True), controller="exported", rule_base="grid",
        theta0=theta0, noise=noise == "noise", horizon=20.0, sample_time=1.0 / rate,
        discretisation=scheme, seed=0)
    return runner.run(e).summary


@pytest.mark.parametrize("scenario", ["random-noise"] + (
    ["random-clean", "nominal-clean", "nominal-noise"] if LONG else []))
def test_implicit_torque_varies_ten_times_less_than_explicit_at_1khz(scenario):
    for sc in (scenario,):
        ex, im = sampled(sc, 1000, "explicit"), sampled(sc, 1000, "implicit")
        ratio = np.asarray(ex["tau_tv_per_s"]) / np.asarray(im["tau_tv_per_s"])
        assert ratio.min() >= TV_RATIO, (sc, ratio)


@pytest.mark.skipif(not LONG, reason="set RMFC_LONG_RUN=1: 12 runs of 20 s")
@pytest.mark.parametrize("rate", [1000, 500, 250])
def test_every_run_is_finite_in_its_box_and_nominal_beats_random(rate):
    runs = {sc: sampled(sc, rate, "implicit") for sc in SCENARIOS}
    assert all(s["finite"] and s["theta_in_box"] for s in runs.values())
    if rate >= 500:  # the issue asks it at 1 kHz and 500 Hz; 250 Hz: bounded and finite
        for kind in ("clean", "noise"):
            nominal = np.asarray(runs[f"nominal-{kind}"]["rms"]["2-10"])
            random = np.asarray(runs[f"random-{kind}"]["rms"]["2-10"])
            assert np.all(nominal < random), (kind, nominal, random)


@pytest.mark.skipif(not LONG, reason="set RMFC_LONG_RUN=1: the four converged continuous "
                                     "runs take about 3 minutes")
@pytest.mark.parametrize("rate", [1000, 500])
def test_sampled_rms_within_twice_the_continuous_run(rate):
    continuous = {r.experiment.name: r.summary["rms"]["10-20"]
                  for r in runner.run_all(presets.paper_experiments(), jobs=runner.default_jobs())}
    for sc in SCENARIOS:
        got = np.asarray(sampled(sc, rate, "implicit")["rms"]["10-20"])
        bound = np.maximum(2 * np.asarray(continuous[sc]), RMS_FLOOR)
        assert np.all(got <= bound), (sc, got, bound)
