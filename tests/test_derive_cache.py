"""On-disk cache of derived models: hits, corrupt or partial entries rebuilt (never used),
keys that change with the arm and the version, and concurrent writers."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
from dataclasses import replace

import numpy as np
import pytest

import derive
from derive import cache

Q, QD, TAU = np.array([0.3, -0.7]), np.array([1.0, 2.0]), np.array([3.0, -4.0])


def same_numbers(a, b):
    # identical program and inputs: bit-for-bit equal results
    return (np.array_equal(a.mass_matrix(Q), b.mass_matrix(Q))
            and np.array_equal(a.forward_dynamics(Q, QD, TAU), b.forward_dynamics(Q, QD, TAU))
            and np.array_equal(np.array(a.Cqd(Q, QD)), np.array(b.Cqd(Q, QD))))


def entry_path(tmp_path, arm):
    return tmp_path / f"{cache.arm_key(arm)}.json"


def test_miss_then_hit(tmp_path):
    arm = derive.paper_arm()
    first = derive.derive_dynamics(arm, cache_dir=tmp_path)
    assert not first.stats.cache_hit and entry_path(tmp_path, arm).is_file()
    second = derive.derive_dynamics(arm, cache_dir=tmp_path)
    assert second.stats.cache_hit and second.model == first.model
    assert same_numbers(first, second)
    assert not list(tmp_path.glob("*.tmp"))


def test_default_directory_follows_environment(tmp_path, monkeypatch):
    monkeypatch.setenv("RMFC_CACHE_DIR", str(tmp_path))
    assert cache.default_cache_dir() == tmp_path / "derive"
    dyn = derive.derive_dynamics(derive.paper_arm())
    assert dyn.stats.cache_path.startswith(str(tmp_path / "derive"))
    monkeypatch.delenv("RMFC_CACHE_DIR")
    assert cache.default_cache_dir().parts[-2:] == ("rmfc-codegen", "derive")


def test_no_cache_writes_nothing(tmp_path):
    derive.derive_dynamics(derive.paper_arm(), cache=False, cache_dir=tmp_path)
    assert not list(tmp_path.iterdir())


@pytest.mark.parametrize("damage", ["truncate", "flip", "empty", "wrong_model", "not_json"])
def test_corrupt_entry_is_rebuilt_not_used(tmp_path, damage):
    arm = derive.paper_arm()
    good = derive.derive_dynamics(arm, cache_dir=tmp_path)
    path = entry_path(tmp_path, arm)
    text = path.read_text()
    if damage == "truncate":  # a partial write
        path.write_text(text[: len(text) // 2])
    elif damage == "flip":  # one changed digit in a coefficient: checksum mismatch
        i = text.index("7.02")
        path.write_text(text[:i] + "8" + text[i + 1:])
    elif damage == "empty":
        path.write_text("")
    elif damage == "wrong_model":  # valid checksum, but the model is not this arm's shape
        payload = json.loads(text.partition("\n")[2])
        payload["model"]["H"] = payload["model"]["H"][:1]
        body = json.dumps(payload)
        path.write_text(cache._checksum(body) + "\n" + body)
    else:
        body = "{not json"
        path.write_text(cache._checksum(body) + "\n" + body)
    rebuilt = derive.derive_dynamics(arm, cache_dir=tmp_path)
    assert not rebuilt.stats.cache_hit
    assert same_numbers(good, rebuilt)
    assert cache.read(tmp_path, cache.arm_key(arm)) is not None  # repaired on disk
    assert derive.derive_dynamics(arm, cache_dir=tmp_path).stats.cache_hit


def test_key_depends_on_content_and_version(monkeypatch):
    arm = derive.paper_arm()
    heavier = replace(arm, links=(arm.links[0], replace(arm.links[1], mass=7.03)))
    renamed = replace(arm, name="other")
    keys = {cache.arm_key(arm), cache.arm_key(heavier), cache.arm_key(renamed)}
    assert len(keys) == 3
    assert cache.arm_key(arm) == cache.arm_key(derive.paper_arm())
    monkeypatch.setattr(cache, "package_version", lambda: "99.0")
    assert cache.arm_key(arm) not in keys


def test_unusable_cache_directory_does_not_stop_derivation(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    dyn = derive.derive_dynamics(derive.paper_arm(), cache_dir=blocker / "sub")
    assert not dyn.stats.cache_hit and dyn.stats.cache_path is None


def test_concurrent_writers_never_expose_partial_entries(tmp_path):
    # Threads race write() against read() on one key; a reader must see either no entry
    # or a complete one with the exact data (atomic rename), never a partial file.
    data = {"model": {"blob": "x" * 200_000}, "derive_seconds": 1.0}
    seen, errors = [], []

    def writer():
        for _ in range(20):
            cache.write(tmp_path, "k" * 64, data)

    def reader():
        for _ in range(200):
            got = cache.read(tmp_path, "k" * 64)
            if got is not None:
                seen.append(got["model"]["blob"] == data["model"]["blob"])

    threads = [threading.Thread(target=f) for f in (writer, writer, reader, reader)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors and all(seen)
    assert cache.read(tmp_path, "k" * 64)["model"] == data["model"]
    assert not list(tmp_path.glob("*.tmp"))


def test_two_processes_deriving_the_same_arm(tmp_path):
    code = ("import sys, derive; d = derive.derive_dynamics(derive.shipped_arm('planar_3link'),"
            " cache_dir=sys.argv[1]); print(repr(d.mass_matrix([0.1, 0.2, 0.3]).tolist()))")
    procs = [subprocess.Popen([sys.executable, "-c", code, str(tmp_path)],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for _ in range(2)]
    outs = [p.communicate(timeout=120) for p in procs]
    assert all(p.returncode == 0 for p in procs), outs
    assert outs[0][0] == outs[1][0]
    arm = derive.shipped_arm("planar_3link")
    assert cache.read(tmp_path, cache.arm_key(arm)) is not None
    assert not list(tmp_path.glob("*.tmp"))
    assert derive.derive_dynamics(arm, cache_dir=tmp_path).stats.cache_hit
