"""`rmfc campaign`: the spec and its validation, run keys, plant perturbations, sampled-loop
devices, the Dask engine (rows as runs finish, resume, a failing run, a killed worker, Ctrl-C,
models shipped to workers without the client's disk), on short runs of the paper arm (0.2 s
horizon; one LocalCluster of 2 workers shared by the engine tests)."""

from __future__ import annotations

import hashlib
import json
import os
import re
import signal
import time
from dataclasses import replace

import numpy as np
import pytest
from scipy.integrate import solve_ivp

import derive
import rmfc_codegen
from rmfc_codegen.cli import campaign as command
from rmfc_codegen.cli import main
from rmfc_codegen.errors import CampaignError
from rmfc_codegen.experiments import campaign, runner
from rmfc_codegen.experiments.perturb import perturbed_plant
from rmfc_codegen.reference_twolink import TwoLinkArm
from tests.conftest import require

distributed = require("distributed")
require("pyarrow")

import pyarrow.parquet as pq  # noqa: E402

from rmfc_codegen.experiments import campaign_engine as engine  # noqa: E402
from rmfc_codegen.experiments import campaign_ship  # noqa: E402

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
    ({"base": {"loop": "sampled", "delay": 101}}, "base.delay: 101 must be [0, 100] samples"),
    ({"base": {"loop": "sampled", "sample_rate": 50.0}},
     "base.sample_rate: 50.0 must be [100, 20000] Hz"),
    ({"base": {"loop": "sampled", "quantisation": 1}},
     "base.quantisation: 1 must be [2, 2**30] counts per revolution"),
    ({"base": {"loop": "sampled", "effort_factor": 0.0}},
     "base.effort_factor: 0.0 must be [0.05, 100] x the largest torque of the reference path"),
    ({"base": {"loop": "sampled", "discretisation": "trapezoid"}},
     "base.discretisation: 'trapezoid' must be one of implicit, explicit"),
    ({"axes": {"viscous": [-1.0]}},
     "axes.viscous[0]: -1.0 must be [0, 10000] N m s/rad on every joint"),
    ({"axes": {"armature": [0.0, 2e3]}},
     "axes.armature[1]: 2000.0 must be [0, 1000] kg m^2 on every joint"),
    ({"axes": {"coulomb": [0.0, 1.0]}},
     "axes.coulomb: applies to loop = 'sampled' only, and no run of this campaign"),
    ({"base": {"delay": 2}}, "base.delay: applies to loop = 'sampled' only"),
    ({"base": {"loop": "sampled", "step": 0.001}}, "base.step: applies to loop = 'continuous'"),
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
    runs = campaign.build_runs(spec(axes={"loop": ["continuous", "sampled"],
                                          "sample_rate": [500.0, 1000.0],
                                          "viscous": [0.0, 0.5]}))
    # 2 seeds x 2 noise: continuous runs have no sample rate nor friction, so those axes
    # collapse for them (4 runs); the sampled ones take every level (16)
    assert len(runs) == 4 + 16
    cont = [r for r in runs if r.params["loop"] == "continuous"]
    assert len(cont) == 4 and all(r.params[k] is None for r in cont
                                  for k in campaign.SAMPLED_ONLY)


def test_a_sampled_run_is_implicit_on_the_casadi_controller_with_its_devices() -> None:
    p = {"loop": "sampled", "viscous": 0.5, "coulomb": 0.25, "armature": 0.01,
         "quantisation": 4096, "delay": 2}
    loop = campaign.build_runs(spec(base=p), max_runs=1)[0].experiment.loop
    assert (loop.controller, loop.discretisation) == ("casadi", "implicit")
    assert (loop.viscous, loop.coulomb, loop.armature) == ((0.5, 0.5), (0.25, 0.25),
                                                           (0.01, 0.01))
    assert (loop.quantisation, loop.delay, loop.effort) == (4096, 2, None)
    plain = campaign.build_runs(spec(base={"loop": "sampled"}), max_runs=1)[0].experiment.loop
    assert plain.viscous is plain.coulomb is plain.armature is None  # frictionless: no terms
    with pytest.raises(CampaignError, match=r"^run 0 \(.*\): --quantisation and --delay run "
                                            r"with --controller casadi"):
        campaign.build_runs(spec(base={**p, "controller": "exported",
                                       "discretisation": "explicit"}))


def test_the_effort_limit_is_its_factor_times_the_reference_paths_largest_torque() -> None:
    """Against an independent computation: the textbook two-link closed form
    (reference_twolink, the nominal arm: the design model) along the reference ODE of eq. 3
    solved by SciPy, on the path's 0.01 s grid over 20 s."""
    e = campaign.build_runs(spec(base={"loop": "sampled", "effort_factor": 1.5}),
                            max_runs=1)[0].experiment
    ref = e.config.reference
    l1, l2, amp = np.asarray(ref.l1), np.asarray(ref.l2), np.asarray(ref.amplitude)
    w, ph = np.asarray(ref.frequency), np.asarray(ref.phase)

    def rhs(t, s):
        q, qd = s[:2], s[2:]
        return np.r_[qd, l1 * q + l2 * qd + amp * np.sin(w * t + ph)]

    t = np.linspace(0.0, 20.0, 2001)
    sol = solve_ivp(rhs, (0.0, 20.0), np.r_[ref.q0, ref.qd0], t_eval=t, rtol=1e-11,
                    atol=1e-12)
    arm = TwoLinkArm.paper(nominal=True)
    taus = []
    for k, tk in enumerate(t):
        s = sol.y[:, k]
        qdd = rhs(tk, s)[2:]
        taus.append(arm.mass_matrix(s[:2]) @ qdd + arm.coriolis(s[:2], s[2:])
                    + arm.gravity(s[:2]))
    np.testing.assert_allclose(e.loop.effort, 1.5 * np.abs(taus).max(axis=0), rtol=1e-6)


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
    with engine.cluster_client(workers=2) as c:  # the command's own local cluster
        yield c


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
    assert out.shipped == 3  # its workers may not share this disk: model, plant, library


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


DEVICES = {"loop": "sampled", "horizon": 0.2, "rule_base": "grid", "viscous": 0.5,
           "coulomb": 0.5, "armature": 0.01, "effort_factor": 0.3, "quantisation": 65536,
           "delay": 1}


def test_a_sampled_row_is_the_runners_summary_and_its_clamped_torque(tmp_path, client) -> None:
    runs = campaign.build_runs(spec(base=DEVICES, axes={"seed": [0], "noise": [True]}))
    row = engine.run_campaign(runs, tmp_path, client=client, progress=False,
                              keep_trajectories=True).table.to_pylist()[0]
    result = runner.run(runs[0].experiment)
    expected = campaign.flatten_summary(result.summary, result.trajectory.tau,
                                        result.trajectory.effort)
    assert {k: row[k] for k in expected} == expected  # bit for bit, through the engine
    limit = np.array([row["effort_limit_j1"], row["effort_limit_j2"]])
    np.testing.assert_array_equal(limit, runs[0].experiment.loop.effort)
    with np.load(tmp_path / row["trajectory"]) as z:
        tau = z["tau"]
    assert np.all(np.abs(tau) <= limit)  # the clamp: no torque beyond its limit
    at_limit = (np.abs(tau) >= limit * (1 - 1e-12)).mean(axis=0)
    assert 0 < at_limit.min() and [row["saturation_fraction_j1"],
                                   row["saturation_fraction_j2"]] == list(at_limit)
    for k in ("tau_tv_per_s_j1", "lyapunov_at_window_end_0_2", "lyapunov_max_increase"):
        assert np.isfinite(row[k]), k
    assert row["theta_in_box"] is not None and row["finite"] is True
    frictionless = campaign.build_runs(spec(base={**DEVICES, "viscous": 0.0}), max_runs=1)
    assert frictionless[0].key != runs[0].key


def test_every_summary_value_has_a_column(direct) -> None:
    sampled = runner.run(campaign.build_runs(spec(base=DEVICES), max_runs=1)[0].experiment)
    for result in (direct[1], sampled):
        flat = campaign.flatten_summary(result.summary, result.trajectory.tau,
                                        getattr(result.trajectory, "effort", None))
        names = campaign.columns([campaign.Run(0, "k", {}, result.experiment)])
        assert set(flat) <= set(names), set(flat) - set(names)


def test_results_reuse_the_combined_file_but_follow_a_rewritten_row(tmp_path, client) -> None:
    runs = campaign.build_runs(spec(), max_runs=2)
    first = engine.run_campaign(runs, tmp_path, client=client, progress=False)
    rows = first.table.to_pylist()
    changed = {**rows[1], "status": "error", "error": "rewritten"}
    engine.write_row(tmp_path, changed, engine.schema(runs))
    again = engine.combine(tmp_path, runs, engine.schema(runs)).to_pylist()
    assert again == [rows[0], changed]
    swapped = [replace(r, index=i) for i, r in enumerate(runs[::-1])]  # another spec's order
    assert engine.combine(tmp_path, swapped, engine.schema(runs)).to_pylist() == [
        {**changed, "index": 0}, {**rows[0], "index": 1}]


def test_an_interrupt_leaves_every_finished_row_on_disk(tmp_path, client) -> None:
    runs = campaign.build_runs(spec())

    def interrupt(row: dict) -> None:
        if engine.read_rows(tmp_path).num_rows == 2:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        engine.run_campaign(runs, tmp_path, client=client, progress=False, on_row=interrupt)
    table = pq.read_table(tmp_path / engine.RESULTS)
    assert table.num_rows == 2 and set(table["status"].to_pylist()) == {"ok"}
    assert len(list((tmp_path / engine.ROWS).glob("*.parquet"))) == 2


def test_workers_without_the_clients_disk_get_the_compiled_model_shipped(
        tmp_path, client, direct) -> None:
    """Workers whose cache is another, empty folder: the client ships the derived models
    and the compiled closed loop, keyed by their hashes; the workers build nothing (a built
    entry keeps its C source and compile log, a shipped one only the library and meta.json)
    and give the rows of the shared-cache run bit for bit."""
    runs = campaign.build_runs(spec(), max_runs=2)
    shared = engine.run_campaign(runs, tmp_path / "shared", client=client, progress=False)
    cache = tmp_path / "worker-cache"
    cluster = distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=True,
                                       dashboard_address=":0",
                                       env={"RMFC_CACHE_DIR": str(cache)})
    with distributed.Client(cluster) as c:
        out = engine.run_campaign(runs, tmp_path / "shipped", client=c, progress=False)
        installed = c.run(campaign_ship.installed)
    cluster.close()
    sent = campaign_ship.entries_for(runs)
    names = {f"{e.kind}/{e.name}" for e in sent}
    assert {e.kind for e in sent} == {"derive", "build"} and out.shipped == len(sent)
    assert set().union(*map(set, installed.values())) == names  # installed, once each
    assert {p.name for p in (cache / "derive").glob("*.json")} == {
        e.name for e in sent if e.kind == "derive"}
    built = [p for p in (cache / "build").iterdir() if p.is_dir()]
    assert {p.name for p in built} == {e.name for e in sent if e.kind == "build"}
    for entry in built:  # nothing compiled there, and the library is the client's, byte for byte
        assert sorted(p.suffix for p in entry.iterdir()) == [".json", ".so"]
        meta = json.loads((entry / "meta.json").read_text())
        assert hashlib.sha256((entry / meta["library"]).read_bytes()).hexdigest() == (
            meta["sha256"])
    timing = ("run_seconds", "cpu_seconds", "wall_seconds", "worker", "cold", "finished_at")
    a, b = ([{k: v for k, v in r.items() if k not in timing} for r in t.to_pylist()]
            for t in (out.table, shared.table))
    assert a == b and {r["status"] for r in a} == {"ok"}


def test_a_shipment_with_altered_bytes_is_refused(tmp_path, monkeypatch, direct) -> None:
    entry = next(e for e in campaign_ship.entries_for(campaign.build_runs(spec(), max_runs=1))
                 if e.kind == "build")
    monkeypatch.setenv("RMFC_CACHE_DIR", str(tmp_path))  # a worker's empty cache
    digests = entry.digests()
    lib = next(k for k in entry.files if k.endswith(".so"))
    flipped = entry.files[lib][:-1] + bytes([entry.files[lib][-1] ^ 1])  # one bit
    bad = campaign_ship.CacheEntry(entry.kind, entry.name, {**entry.files, lib: flipped})
    with pytest.raises(ValueError, match="bytes differ from their sha256"):
        campaign_ship.install(bad, digests)
    assert not (tmp_path / "build" / entry.name).exists()
    assert campaign_ship.install(entry, digests) and not campaign_ship.install(entry, digests)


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


def test_the_command_after_ctrl_c_resumes_the_first_n_runs_and_writes_the_report(
        tmp_path, capsys, monkeypatch, direct) -> None:
    path = tmp_path / "spec.toml"
    path.write_text(SPEC_TEXT)
    out = tmp_path / "out"
    real = engine.run_campaign

    def interrupted(*args, **kwargs):  # Ctrl-C in the client once the first row is written
        def stop(row: dict) -> None:
            raise KeyboardInterrupt

        return real(*args, **kwargs, on_row=stop)

    monkeypatch.setattr(command.campaign_engine, "run_campaign", interrupted)
    args = ["campaign", str(path), "--out", str(out), "--max-runs", "2", "--workers", "1"]
    assert main(args + ["--quiet"]) == 130
    assert engine.read_rows(out).num_rows == 1 and (out / "results.parquet").is_file()
    monkeypatch.setattr(command.campaign_engine, "run_campaign", real)
    capsys.readouterr()
    assert main(args) == 0  # no --force needed: the rows are this command's
    table = engine.read_rows(out)
    assert table.num_rows == 2 and sorted(table["seed"].to_pylist()) == [0, 1]
    for name in ("results.parquet", "summary.md", "distributions.png", "vs_seed.png"):
        assert (out / name).is_file(), name
    got = capsys.readouterr()
    assert "2 runs: 2 ok" in got.out and "1 runs now (0 failed), 1 skipped" in got.out
    assert "2 runs, 1 on disk already" in got.err
    bar = got.err.strip().splitlines()[-1]  # the progress bar: done, failed, time left
    assert re.search(r"1/1 \[\d\d:\d\d<00:00, .*done=1, failed=0\]", bar), bar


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
