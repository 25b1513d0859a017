"""Shared test fixtures.

``shared_data``: the real third-party data in ``../shared/data`` (``UFG_SHARED_DATA`` overrides). Outside CI a test
that needs it skips with the reason; in CI (``CI=true``) a missing folder is a failure, never a silent skip.

``ufg_env``: a fresh ``UFG_DATA_DIR`` per test so no test touches ``./data``.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]


def in_ci() -> bool:
    return os.environ.get("CI", "").lower() in {"1", "true", "yes"}


def shared_data_dir() -> Path:
    return Path(os.environ.get("UFG_SHARED_DATA", REPO_ROOT.parent / "shared" / "data")).resolve()


def require_shared(*relative: str) -> Path:
    """Return ``shared_data_dir()/relative``; skip (or fail in CI) when it is not there."""
    path = shared_data_dir().joinpath(*relative)
    if not path.exists():
        reason = f"real data not found at {path} (set UFG_SHARED_DATA to the shared/data folder)"
        if in_ci():
            pytest.fail(f"CI=true but {reason}", pytrace=False)
        pytest.skip(reason)
    return path


@pytest.fixture(scope="session")
def shared_data() -> Path:
    return require_shared()


@pytest.fixture()
def ufg_env(tmp_path, monkeypatch) -> Path:
    """Point every UFG_* path at a fresh temporary data dir; returns that dir."""
    data = tmp_path / "ufg-data"
    data.mkdir()
    monkeypatch.setenv("UFG_DATA_DIR", str(data))
    monkeypatch.delenv("UFG_DATABASE_URL", raising=False)
    from server.core.config import get_settings

    get_settings(fresh=True)
    yield data
    # Only drop the cache: monkeypatch restores the environment after this teardown, and the next
    # get_settings() call must read the restored one, not this test's temp dir.
    from server.core.config import _cached

    _cached.cache_clear()


SERIAL_FILES = frozenset({
    "test_benchmarks.py",  # bench smokes that count frames against a clock
    "test_capture_legacy.py",  # streams a video at its frame rate
    "test_server_deploy.py",
    "test_server_crash.py",
    "test_server_idle_sessions.py",
    "test_capture_lift_async.py",
    "test_session_workers.py",
})
"""Test files that time things against a wall clock: ``make test`` runs them (and every ``browser`` test) in its
second, one-process phase, after the rest has run on two workers (scripts/run-tests.sh)."""


def pytest_collection_modifyitems(config, items) -> None:
    serial = pytest.mark.serial
    for item in items:
        if item.path.name in SERIAL_FILES or item.get_closest_marker("browser") is not None:
            item.add_marker(serial)
