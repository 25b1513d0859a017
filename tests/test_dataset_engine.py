"""The batch engines (server/dataset/engine.py): local and Ray give the same verdicts, bit for bit, on real
candidates and on the lift tests of real grasps (a real local Ray, ``num_cpus=2``, started once for the module);
hands and objects travel by content hash; a killed worker's chunk is run again; ``--engine ray`` with no cluster is
a clear error; docker-compose.yml's cluster services."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import yaml

from server.dataset.assets import BundleError, hand_bundle, object_bundle, unpack, unpacked
from server.dataset.engine import EngineError, LocalEngine, RayEngine, make_engine, run_chunk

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


def _kill_while_running(engine_map, tasks, pid: int) -> list[dict]:
    """``engine_map(tasks)`` with worker ``pid`` killed (SIGKILL) once the batch is under way."""
    box: dict = {}
    runner = threading.Thread(target=lambda: box.setdefault("out", engine_map(tasks)))
    runner.start()
    time.sleep(0.5)
    os.kill(pid, signal.SIGKILL)
    runner.join(timeout=240)
    return box["out"]


def test_a_killed_ray_actor_loses_nothing(ray_engine):
    """An actor killed mid-batch is restarted by Ray and its chunk run again: every result, the same."""
    import ray

    pid = ray.get(ray_engine.actors[0].pid.remote())
    out = _kill_while_running(ray_engine.map, TASKS, pid)
    assert [_comparable(r) for r in out] == [_comparable(r) for r in run_chunk(TASKS)]
    assert ray.get(ray_engine.actors[0].pid.remote()) != pid  # a fresh process took the chunk


def test_a_killed_local_worker_loses_nothing():
    engine = LocalEngine(2)
    try:
        engine.map(TASKS[:2])  # the pool's two processes started
        pid = next(iter(engine._pool._processes))  # type: ignore[union-attr]
        out = _kill_while_running(engine.map, TASKS, pid)
        assert [_comparable(r) for r in out] == [_comparable(r) for r in run_chunk(TASKS)]
    finally:
        engine.close()


def test_workers_get_hands_and_objects_by_content_hash(ray_engine, ufg_env):
    """A bundle is the same bytes for the same folder (its SHA-256 names it); bytes that do not match the hash are
    refused; a Ray actor unpacks the bundles it was sent from Ray's object store (not a path)."""
    import hashlib

    sha, data = object_bundle("bottle_small")
    assert (sha, data) == object_bundle("bottle_small") and hashlib.sha256(data).hexdigest() == sha
    assert hand_bundle("inspire_left")[0] == hand_bundle("inspire")[0]  # the left hand: the right one, mirrored
    with pytest.raises(BundleError, match="do not match"):
        unpack("0" * 64, data)
    import ray

    ray_engine.map(TASKS[:1])
    assert isinstance(ray_engine._sent[sha], ray.ObjectRef)  # put into Ray's object store once
    assert unpacked(sha) is None  # the driver of a Ray batch unpacks nothing itself; the actors did, in theirs:
    assert ray.get(ray.remote(num_cpus=0)(lambda: unpacked(sha) is not None).remote())


def test_lift_tests_on_ray_are_the_threads_verdicts(ray_engine, ufg_env):
    """``ufg sim relift --engine ray``'s path: real grasps' lift tests on the actors equal the threads' bit for bit."""
    import json

    from server.sim.relift import rejudge

    records = []
    for rec in ray_engine.map(TASKS):
        if rec["ok"]:
            records.append(json.loads(json.dumps(rec["record"], default=str)))
    assert records
    remote = rejudge(records, engine=ray_engine)
    local = rejudge(records, workers=1)
    strip = lambda rs: [{**r.to_dict(), "lift": {**r.to_dict()["lift"], "wall_time_s": 0}} for r in rs]
    assert strip(remote) == strip(local)
    assert all(r.result is not None and r.result.passed == r.stored_passed for r in remote)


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
