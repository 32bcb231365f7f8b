"""`rmfc campaign`: the spec and its validation, run keys, plant perturbations, and the Dask
engine (rows as runs finish, resume, a failing run, a killed worker), on short runs of the
paper arm (0.2 s horizon; one LocalCluster of 2 workers shared by the engine tests)."""

from __future__ import annotations

import os
import re
import signal
import time
from dataclasses import replace

import numpy as np
import pytest

import derive
import rmfc_codegen
from rmfc_codegen.cli import campaign as command
from rmfc_codegen.cli import main
from rmfc_codegen.errors import CampaignError
from rmfc_codegen.experiments import campaign, runner
from rmfc_codegen.experiments.perturb import perturbed_plant
from tests.conftest import require

distributed = require("distributed")
require("pyarrow")

from rmfc_codegen.experiments import campaign_engine as engine  # noqa: E402

SMALL = {
    "campaign": {"name": "small"},
    "base": {"arm": "paper_2link", "horizon": 0.2, "theta0": "random"},
    "axes": {"seed": {"range": [0, 2]}, "noise": [False, True]},
}


def spec(**changes: dict) -> campaign.CampaignSpec:
    data = {k: dict(v) for k, v in SMALL.items()}
    for table, values in changes.items():
        data[table].update(values)
    return campaign.parse_spec(data, "test.toml")


# --- the spec ------------------------------------------------------------------------------


@pytest.mark.parametrize("data, message", [
    ({"base": {"colour": 1}}, "base.colour: unknown field"),
    ({"axes": {"payload": [0.0, 1.5]}}, "axes.payload[1]: 1.5 must be [0, 1]"),
    ({"axes": {"payload": {"low": 0.0, "high": 0.3}}},
     "axes.payload: a { low, high } range needs campaign.sampling = 'lhs'"),
    ({"campaign": {"sampling": "lhs"}}, "campaign.samples: None must be an integer in"),
    ({"base": {"noise_level": -1.0}}, "base.noise_level: -1.0 must be [0, 100]"),
    ({"base": {"loop": "hybrid"}}, "base.loop: 'hybrid' must be one of continuous, sampled"),
    ({"axes": {"seed": [1, 1]}}, "axes.seed: repeated levels"),
    ({"axes": {"friction": [0.1]}}, "axes.friction: not a parameter that can be swept"),
])
def test_a_bad_spec_is_one_message_naming_the_field(data: dict, message: str) -> None:
    with pytest.raises(CampaignError, match="^" + re.escape(message)):
        spec(**data)


def test_a_run_the_experiment_refuses_is_named_before_anything_runs() -> None:
    with pytest.raises(CampaignError, match=r"run 0 \(.*step=0.007.*\): --horizon 0.2 s must "
                                            r"be a whole multiple of --step"):
        campaign.build_runs(spec(base={"step": 0.007}))


def test_grid_order_is_the_specs_first_axis_slowest_and_max_runs_its_prefix() -> None:
    runs = campaign.build_runs(spec())
    assert [(r.params["seed"], r.params["noise"]) for r in runs] == [
        (0, False), (0, True), (1, False), (1, True)]
    assert [r.key for r in campaign.build_runs(spec(), max_runs=3)] == [r.key for r in runs[:3]]


def test_latin_hypercube_puts_one_draw_in_each_stratum_and_is_seeded() -> None:
    s = spec(campaign={"sampling": "lhs", "samples": 16, "seed": 3},
             axes={"payload": {"low": 0.0, "high": 0.32}, "seed": {"range": [0, 1000]}})
    params = campaign.expand(s)
    strata = sorted(int(p["payload"] / 0.02) for p in params)
    assert strata == list(range(16))
    assert params == campaign.expand(s)
    other = campaign.expand(replace(s, seed=4))
    assert [p["payload"] for p in other] != [p["payload"] for p in params]


def test_keys_are_stable_unique_and_follow_parameters_arms_and_version(monkeypatch) -> None:
    runs = campaign.build_runs(spec())
    keys = [r.key for r in runs]
    assert len(set(keys)) == len(keys)
    assert keys == [r.key for r in campaign.build_runs(spec())]
    heavier = campaign.build_runs(spec(base={"payload": 0.1}))
    assert not set(keys) & {r.key for r in heavier}
    monkeypatch.setattr(rmfc_codegen, "__version__", "9.9.9")
    assert not set(keys) & {r.key for r in campaign.build_runs(spec())}


def test_parameters_that_do_not_apply_do_not_make_new_runs() -> None:
    runs = campaign.build_runs(spec(axes={"sample_rate": [500.0, 1000.0]}))
    assert len(runs) == 4  # continuous runs have no sample rate: the axis collapses
    assert all(r.params["sample_rate"] is None for r in runs)


def test_a_sampled_run_has_its_rate_and_the_noise_held_per_sample() -> None:
    runs = campaign.build_runs(spec(base={"loop": "sampled", "noise": True,
                                          "noise_level": 2.0}, axes={"sample_rate": [500.0]}))
    assert [r.params["noise"] for r in runs] == [False, True, False, True]
    e = runs[1].experiment
    assert e.loop.sample_time == 0.002 and e.config.noise.period == 0.002
    assert e.config.noise.enabled and e.config.noise.seed == 0
    assert e.config.noise.high == pytest.approx(2 * 0.05) and runs[1].params["noise_level"] == 2
    assert runs[0].params["noise_level"] is None and not runs[0].experiment.config.noise.enabled
    assert derive.arm_to_mapping(e.model) == derive.arm_to_mapping(derive.paper_arm(True))


# --- plant perturbations ---------------------------------------------------------------------


def test_a_planar_payload_adds_its_inertia_about_the_joint() -> None:
    arm = derive.paper_arm()
    last, new = arm.links[-1], perturbed_plant(arm, payload=0.3).links[-1]
    dm = 0.3 * last.mass
    about_joint = lambda link: link.inertia + link.mass * sum(c * c for c in link.com)  # noqa: E731
    assert new.mass == pytest.approx(last.mass + dm)
    assert about_joint(new) == pytest.approx(about_joint(last) + dm * last.length ** 2)
    assert perturbed_plant(arm).links == arm.links


def test_a_dh_payload_sits_at_frame_n_and_mass_scale_scales_every_link() -> None:
    arm = derive.shipped_arm("ur5_like")
    last, new = arm.links[-1], perturbed_plant(arm, payload=0.5).links[-1]

    def about_origin(link) -> np.ndarray:
        c = np.array(link.com)
        return np.array(link.inertia) + link.mass * ((c @ c) * np.eye(3) - np.outer(c, c))

    np.testing.assert_allclose(about_origin(new), about_origin(last), atol=1e-12)
    np.testing.assert_allclose(np.array(new.com) * new.mass, np.array(last.com) * last.mass)
    scaled = perturbed_plant(arm, mass_scale=1.2)
    assert [b.mass for b in scaled.links] == pytest.approx([1.2 * a.mass for a in arm.links])


# --- the engine ------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def client():
    cluster = distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                       dashboard_address=":0")
    with distributed.Client(cluster) as c:
        yield c
    cluster.close()


@pytest.fixture(scope="module")
def direct():
    """The first run by the runner in this process (it also fills the compile cache)."""
    run = campaign.build_runs(spec())[1]
    return run, runner.run(run.experiment)


def test_rows_equal_runs_metrics_equal_the_runners_and_a_rerun_runs_nothing(
        tmp_path, client, direct) -> None:
    runs = campaign.build_runs(spec())
    seen: list[int] = []
    out = engine.run_campaign(runs, tmp_path, client=client, progress=False,
                              on_row=lambda row: seen.append(engine.read_rows(tmp_path).num_rows))
    assert seen == [1, 2, 3, 4]  # each row on disk as its run finished
    rows = out.table.to_pylist()
    assert [r["key"] for r in rows] == [r.key for r in runs]
    assert {r["status"] for r in rows} == {"ok"} and out.ran == 4
    run, result = direct
    mine = next(r for r in rows if r["key"] == run.key)
    expected = campaign.flatten_summary(result.summary, result.trajectory.tau)
    assert expected and {k: mine[k] for k in expected} == expected
    assert all(mine[k] is None for k in ("rms_2_10_j1", "failed_steps"))
    stamps = {p.name: p.stat().st_mtime_ns for p in (tmp_path / engine.ROWS).iterdir()}
    again = engine.run_campaign(runs, tmp_path, client=client, progress=False)
    assert (again.ran, again.skipped) == (0, 4)
    assert stamps == {p.name: p.stat().st_mtime_ns for p in (tmp_path / engine.ROWS).iterdir()}
    assert again.table.to_pylist() == rows


def test_a_run_that_raises_is_a_row_with_its_error_and_the_rest_go_on(tmp_path, client) -> None:
    good = campaign.build_runs(spec(), max_runs=1)[0]
    bad = campaign.Run(1, "0" * 64, good.params, replace(good.experiment, horizon=-1.0))
    out = engine.run_campaign([good, bad], tmp_path, client=client, progress=False)
    by_key = {r["key"]: r for r in out.table.to_pylist()}
    assert by_key[good.key]["status"] == "ok" and by_key[good.key]["error"] is None
    assert by_key[bad.key]["status"] == "error" and out.failed == 1
    assert by_key[bad.key]["error"] == (
        "ExperimentError: --horizon must be a positive number of seconds, got -1.0")
    retried = engine.run_campaign([good, bad], tmp_path, client=client, progress=False,
                                  retry_errors=True)
    assert (retried.ran, retried.skipped) == (1, 1)


def test_the_same_campaign_goes_to_an_existing_scheduler(tmp_path, client) -> None:
    runs = campaign.build_runs(spec(), max_runs=2)
    out = engine.run_campaign(runs, tmp_path, scheduler=client.scheduler.address,
                              progress=False)
    assert out.ran == 2 and [r["status"] for r in out.table.to_pylist()] == ["ok", "ok"]
    assert len(client.scheduler_info()["workers"]) == 2  # its workers, not a new cluster's


def test_a_nonfinite_metric_makes_the_row_nonfinite() -> None:
    assert engine._finite({"rms_0_2_j1": 0.1, "finite": True})
    assert not engine._finite({"rms_0_2_j1": float("nan"), "finite": True})
    assert not engine._finite({"rms_0_2_j1": 0.1, "finite": False})


def test_kept_trajectories_are_stored_and_named_in_the_row(tmp_path, client) -> None:
    runs = campaign.build_runs(spec(), max_runs=1)
    row = engine.run_campaign(runs, tmp_path, client=client, progress=False,
                              keep_trajectories=True).table.to_pylist()[0]
    with np.load(tmp_path / row["trajectory"]) as z:
        assert z["q"].shape == (201, 2) and z["t"][-1] == pytest.approx(0.2)


def test_a_killed_worker_is_replaced_and_its_runs_retried(tmp_path, direct) -> None:
    runs = campaign.build_runs(spec(base={"horizon": 1.0}, axes={"seed": {"range": [0, 3]}}))
    cluster = distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                       dashboard_address=":0")
    killed: list[int] = []
    with distributed.Client(cluster) as c:
        before = c.run(os.getpid)

        in_flight: list[str] = []

        def kill_one(row: dict) -> None:  # after the first row, kill a worker that has runs
            if not killed:
                addr, keys = next((a, k) for a, k in c.processing().items() if k)
                os.kill(before[addr], signal.SIGKILL)
                killed.append(before[addr])
                in_flight.extend(k.removeprefix("rmfc-run-") for k in keys)

        out = engine.run_campaign(runs, tmp_path, client=c, progress=False, on_row=kill_one)
        deadline = time.monotonic() + 30
        while len(c.scheduler_info()["workers"]) < 2 and time.monotonic() < deadline:
            time.sleep(0.2)
        after = set(c.run(os.getpid).values())
    cluster.close()
    rows = out.table.to_pylist()
    assert len(rows) == len(runs) == 6 and {r["status"] for r in rows} == {"ok"}
    assert sorted(r["key"] for r in rows) == sorted({r.key for r in runs})
    assert len(list((tmp_path / engine.ROWS).glob("*.parquet"))) == 6
    assert killed[0] not in after and len(after) == 2
    retried = [r for r in rows if r["key"] in in_flight]
    assert retried and all(r["worker"].split(":")[1] != str(killed[0]) for r in retried)


# --- the command -----------------------------------------------------------------------------


SPEC_TEXT = """
[campaign]
name = "cli"
[base]
arm = "paper_2link"
horizon = 0.2
[axes]
seed = { range = [0, 10] }
"""


def test_the_command_runs_the_first_n_runs_and_writes_the_report(tmp_path, capsys,
                                                                   direct) -> None:
    path = tmp_path / "spec.toml"
    path.write_text(SPEC_TEXT)
    out = tmp_path / "out"
    code = main(["campaign", str(path), "--out", str(out), "--max-runs", "2", "--workers", "2",
                 "--quiet"])
    assert code == 0
    table = engine.read_rows(out)
    assert table.num_rows == 2 and sorted(table["seed"].to_pylist()) == [0, 1]
    for name in ("results.parquet", "summary.md", "distributions.png", "vs_seed.png"):
        assert (out / name).is_file(), name
    assert "2 runs: 2 ok" in capsys.readouterr().out


def test_the_command_refuses_a_bad_spec_in_one_line(tmp_path, capsys) -> None:
    path = tmp_path / "spec.toml"
    path.write_text(SPEC_TEXT.replace("horizon = 0.2", "horizon = -3.0"))
    assert main(["campaign", str(path), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert err == "rmfc campaign: base.horizon: -3.0 must be (0, 1e4] s\n"
    assert not (tmp_path / "o").exists()


def test_without_the_extra_the_command_says_what_to_install(tmp_path, capsys,
                                                             monkeypatch) -> None:
    monkeypatch.setattr(command, "campaign_engine", None)
    path = tmp_path / "spec.toml"
    path.write_text(SPEC_TEXT)
    assert main(["campaign", str(path), "--out", str(tmp_path / "o")]) == 2
    assert capsys.readouterr().err == (
        "rmfc campaign needs the [campaign] extra: pip install 'rmfc-codegen[campaign]'\n")
