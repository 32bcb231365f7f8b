"""Suite-wide: derived models and compiled builds go to a cache of this test session, never
to the user's ~/.cache, so a run neither depends on nor leaves behind earlier entries.
Tests about the cache itself point RMFC_CACHE_DIR at their own folders."""

from __future__ import annotations

import importlib
import os

import pytest


@pytest.fixture(autouse=True, scope="session")
def _session_cache(tmp_path_factory: pytest.TempPathFactory):
    mp = pytest.MonkeyPatch()
    mp.setenv("RMFC_CACHE_DIR", str(tmp_path_factory.mktemp("rmfc-cache")))
    yield
    mp.undo()


def require(module: str) -> object:
    """Import an optional test dependency: skip without it on a developer's machine, fail
    under CI (CI=true), where `.ci/run` installs every extra the tests need, so that a
    missing install step can never turn into silently skipped tests."""
    if os.environ.get("CI"):
        return importlib.import_module(module)
    return pytest.importorskip(module)
