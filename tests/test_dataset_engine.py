"""The batch engines (server/dataset/engine.py): local and Ray give the same verdicts, bit for bit, on real
candidates (a real local Ray, ``num_cpus=2``, started once for the module); ``--engine ray`` with no cluster is a
clear error; docker-compose.yml's cluster services."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from server.dataset.engine import EngineError, LocalEngine, RayEngine, make_engine

REPO = Path(__file__).resolve().parents[1]
TASKS = [{"hand": "inspire", "object": "bottle_small", "template": "bottle_wrap", "seed": 7, "index": i}
         for i in range(3)]


def _comparable(result: dict) -> dict:
    rec = dict(result["record"] or {})
    for key in ("created_at", "updated_at"):
        rec.pop(key, None)
    return {**result, "record": rec}


@pytest.fixture(scope="module")
def ray_engine():
    import ray

    engine = RayEngine("local", num_cpus=2)
    yield engine
    ray.shutdown()


def test_local_and_ray_give_identical_verdicts(ray_engine):
    local = LocalEngine(1).map(TASKS)
    remote = ray_engine.map(TASKS)
    assert [r["index"] for r in remote] == [0, 1, 2]
    assert [_comparable(r) for r in remote] == [_comparable(r) for r in local]
    assert any(r["ok"] for r in local)  # a real verdict, with a record to compare


def test_ray_without_a_cluster_is_a_clear_error(ufg_env):
    """``--engine ray`` at an address where no cluster runs: exit 2 and a message, no silent fallback, nothing
    written (in a subprocess: this module's own local Ray is running)."""
    env = {**os.environ, "PYTHONPATH": str(REPO), "UFG_RAY_ADDRESS": "127.0.0.1:1"}
    run = lambda *argv: subprocess.run([sys.executable, "-m", "server.cli", *argv], check=False, cwd=REPO, env=env,
                                       capture_output=True, text=True, timeout=120)
    assert run("db", "upgrade").returncode == 0
    done = run("dataset", "generate", "--hands", "inspire", "--objects", "bottle_small", "--per-object", "1",
               "--engine", "ray", "--no-progress")
    assert done.returncode == 2, done.stderr[-500:]
    assert "no Ray cluster reachable at '127.0.0.1:1'" in done.stderr


def test_engine_choice_and_bad_values(monkeypatch):
    monkeypatch.setenv("UFG_ENGINE", "local")
    assert make_engine(None, workers=1).name == "local"
    with pytest.raises(EngineError, match="unknown engine"):
        make_engine("spark")
    with pytest.raises(EngineError, match="--workers"):
        LocalEngine(0)


def test_compose_cluster_services_run_ray_on_the_studio_image():
    doc = yaml.safe_load((REPO / "docker-compose.yml").read_text(encoding="utf-8"))
    head, worker = doc["services"]["ray-head"], doc["services"]["ray-worker"]
    studio = doc["services"]["studio"]
    for svc in (head, worker):
        assert svc["profiles"] == ["cluster"] and svc["image"] == studio["image"]
        assert svc["command"][:2] == ["ray", "start"] and "--block" in svc["command"]
    assert "--head" in head["command"] and "--port=6379" in head["command"]
    assert "--address=ray-head:6379" in worker["command"]
    assert "profiles" not in studio  # a plain `docker compose up` starts no cluster
