"""One engine for batch work: run judge tasks (:func:`server.dataset.judge.run_candidate`, a generated candidate;
:func:`server.dataset.judge.run_lift`, the lift test of a stored grasp) locally or on a Ray cluster.

:class:`Engine` has one method, :meth:`Engine.map`: the results of a list of tasks, in task order. Tasks travel in
contiguous chunks, one per worker, so a worker builds each (hand, object) scene once and keeps it (a generator's
round is one pair). Hands and objects travel by content hash (:mod:`server.dataset.assets`): the engine adds
``hand_sha`` / ``object_sha`` to each task and makes the bundles reachable once; workers load them from there.

- ``local`` (the default): ``workers`` processes (a ``spawn`` pool; the candidate's execution steps MuJoCo from
  Python, which holds the GIL, so threads would not use a second core); ``workers=1`` runs in this process. The
  bundles are unpacked into this machine's cache, which the processes share. A chunk whose process died (killed,
  out of memory) is run again on a fresh pool (:data:`RETRIES` times), so a killed worker loses nothing.
- ``ray``: ``workers`` long-lived Ray actors (one CPU each) on the cluster at ``address`` (``--ray-address``,
  ``UFG_RAY_ADDRESS``: ``auto``, ``ray://host:10001``; ``local`` starts a local one), started and warmed (imports
  done) when the engine is made; each keeps its compiled scenes between calls, and each bundle is put into Ray's
  object store once (``ray.put``) and fetched by an actor only the first time it needs it. Measured against one
  Ray task per chunk (``bench/generate.py``): a task's worker is whichever Ray leases, cold imports and scenes
  included; actors are the same processes every call. The workers get this checkout on ``PYTHONPATH`` and the
  studio's ``UFG_*`` settings. An actor that died is restarted and its chunk retried by Ray (``max_restarts``,
  ``max_task_retries``). No Ray installed or no cluster reachable is a clear error, never a silent fallback.

Each result is the same whichever engine ran it: a task is a pure function of its dict (seeded generator,
deterministic MuJoCo on one thread).

Public: :class:`Engine`, :class:`LocalEngine`, :class:`RayEngine`, :func:`make_engine`, :func:`run_chunk`,
:class:`EngineError`, :data:`RETRIES`.
"""

from __future__ import annotations

import multiprocessing
import os
import socket
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path
from typing import Any, Protocol

from server.dataset.assets import hand_bundle, object_bundle, unpack, unpacked
from server.dataset.judge import run_candidate, run_lift
from server.errors import UserError

REPO_ROOT = Path(__file__).resolve().parents[2]
ENGINES = ("local", "ray")


class EngineError(UserError):
    code = "engine"


RETRIES = 3


def run_task(task: dict[str, Any]) -> dict[str, Any]:
    """One task by its ``kind``: ``candidate`` (the default) or ``lift``."""

    kind = task.get("kind", "candidate")
    if kind == "lift":
        return run_lift(task)
    if kind != "candidate":
        raise EngineError(f"unknown task kind {kind!r}", code="task_kind")
    return run_candidate(task)


def run_chunk(tasks: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Run tasks one after the other in this process (the unit an engine sends to a worker)."""
    return [run_task(t) for t in tasks]


def _with_bundles(tasks: Sequence[dict[str, Any]], put: Any, sent: dict[str, Any]) -> list[dict[str, Any]]:
    """The tasks with ``hand_sha`` / ``object_sha``; ``put(sha, data)`` makes a bundle reachable to the workers,
    called once per bundle (``sent``: sha -> what ``put`` returned)."""

    shas: dict[tuple[str, str], str] = {}

    def sha_of(kind: str, name: str) -> str:
        if (kind, name) not in shas:
            sha, data = (hand_bundle if kind == "hand" else object_bundle)(name)
            if sha not in sent:
                sent[sha] = put(sha, data)
            shas[kind, name] = sha
        return shas[kind, name]

    return [{**t, "hand_sha": sha_of("hand", str(t["hand"])), "object_sha": sha_of("object", str(t["object"]))}
            for t in tasks]


def _chunks(tasks: Sequence[dict[str, Any]], n: int) -> list[list[dict[str, Any]]]:
    """Split into about ``n`` contiguous chunks (task order kept)."""
    tasks = list(tasks)
    n = max(1, min(n, len(tasks)))
    size = -(-len(tasks) // n)
    return [tasks[i : i + size] for i in range(0, len(tasks), size)]


class Engine(Protocol):
    name: str
    workers: int

    def map(self, tasks: Sequence[dict[str, Any]]) -> list[dict[str, Any]]: ...

    def close(self) -> None: ...


class LocalEngine:
    """``workers`` local processes (1: this process)."""

    name = "local"

    def __init__(self, workers: int = 2) -> None:
        if isinstance(workers, bool) or not isinstance(workers, int) or not 1 <= workers <= 256:
            raise EngineError(f"--workers must be an integer in 1..256, got {workers!r}")
        self.workers = workers
        self._pool: ProcessPoolExecutor | None = None
        self._sent: dict[str, Any] = {}

    def _new_pool(self) -> ProcessPoolExecutor:
        self._pool = ProcessPoolExecutor(self.workers, mp_context=multiprocessing.get_context("spawn"))
        return self._pool

    def map(self, tasks: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
        if not tasks:
            return []
        tasks = _with_bundles(tasks, unpack, self._sent)
        if self.workers == 1:
            return run_chunk(tasks)
        chunks = _chunks(tasks, self.workers)
        done: dict[int, list[dict[str, Any]]] = {}
        for attempt in range(RETRIES + 1):
            pool = self._pool or self._new_pool()
            futures = {i: pool.submit(run_chunk, c) for i, c in enumerate(chunks) if i not in done}
            try:
                for i, fut in futures.items():
                    done[i] = fut.result()
                break
            except BrokenProcessPool:  # a worker died: the chunks not finished run again on a fresh pool
                for i, fut in futures.items():
                    if i not in done and fut.done() and fut.exception() is None:
                        done[i] = fut.result()
                pool.shutdown(cancel_futures=True)
                self._pool = None
                if attempt == RETRIES:
                    raise EngineError(f"a local worker died {RETRIES + 1} times in one batch", code="worker_died") \
                        from None
        return [r for i in range(len(chunks)) for r in done[i]]

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(cancel_futures=True)
            self._pool = None


class _RayWorker:
    """A Ray actor: keeps its process (imports, compiled scenes, unpacked bundles) between calls."""

    def __init__(self) -> None:
        """Nothing to do: the judge's imports (MuJoCo, the scenes' code) come with this module, so a new actor is
        ready before the first batch is timed."""

    def pid(self) -> int:
        return os.getpid()

    def run(self, tasks: list[dict[str, Any]], refs: dict[str, Any]) -> list[dict[str, Any]]:
        import ray


        for sha, ref in refs.items():
            if unpacked(sha) is None:
                unpack(sha, ray.get(ref))
        return run_chunk(tasks)


class RayEngine:
    """Chunks on ``workers`` Ray actors on the cluster at ``address`` (see the module docstring)."""

    name = "ray"

    def __init__(self, address: str | None = None, workers: int | None = None, **init: Any) -> None:
        try:
            import ray
        except ImportError:
            raise EngineError("--engine ray needs Ray (pip install 'ufg-studio[cluster]')", code="no_ray") from None
        self._ray = ray
        address = address or os.environ.get("UFG_RAY_ADDRESS") or "auto"
        env = {k: v for k, v in os.environ.items() if k.startswith("UFG_")}
        env["PYTHONPATH"] = os.pathsep.join(p for p in (str(REPO_ROOT), os.environ.get("PYTHONPATH", "")) if p)
        if not ray.is_initialized():
            _check_reachable(address)
            try:
                if address == "local":
                    ray.init(runtime_env={"env_vars": env}, include_dashboard=False, **init)
                else:
                    ray.init(address=address, runtime_env={"env_vars": env}, **init)
            except (ConnectionError, RuntimeError, ValueError) as exc:
                raise EngineError(
                    f"--engine ray: no Ray cluster reachable at {address!r} ({exc}); start one (docker compose "
                    "--profile cluster up, or `ray start --head`) or set UFG_RAY_ADDRESS", code="no_cluster",
                ) from None
        self.workers = int(workers or max(1, int(ray.cluster_resources().get("CPU", 1))))
        actor = ray.remote(num_cpus=1, max_restarts=RETRIES, max_task_retries=RETRIES)(_RayWorker)
        self.actors: list[Any] = [actor.remote() for _ in range(self.workers)]
        ray.get([a.pid.remote() for a in self.actors])  # started, imports done
        self._sent: dict[str, Any] = {}

    def map(self, tasks: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
        if not tasks:
            return []
        tasks = _with_bundles(tasks, lambda _sha, data: self._ray.put(data), self._sent)
        refs = []
        for actor, chunk in zip(self.actors, _chunks(tasks, self.workers), strict=False):
            need = {t[k] for t in chunk for k in ("hand_sha", "object_sha")}
            refs.append(actor.run.remote(chunk, {sha: self._sent[sha] for sha in sorted(need)}))
        return [r for part in self._ray.get(refs) for r in part]

    def close(self) -> None:
        for a in self.actors:
            self._ray.kill(a)
        self.actors = []


def _check_reachable(address: str) -> None:
    """A ``host:port`` or ``ray://host:port`` address must accept a TCP connection within 3 s: ``ray.init`` would
    otherwise wait minutes for a head that is not there."""

    if address in ("auto", "local"):
        return
    host, _, port = address.removeprefix("ray://").rpartition(":")
    if not host or not port.isdigit():
        raise EngineError(f"bad Ray address {address!r}: use auto, host:port or ray://host:port", code="bad_address")
    try:
        socket.create_connection((host, int(port)), timeout=3.0).close()
    except OSError as exc:
        raise EngineError(
            f"--engine ray: no Ray cluster reachable at {address!r} ({exc.strerror or exc}); start one (docker "
            "compose --profile cluster up, or `ray start --head`) or set UFG_RAY_ADDRESS", code="no_cluster",
        ) from None


def make_engine(name: str | None = None, workers: int = 2, address: str | None = None) -> Engine:
    """The engine ``name`` (default ``UFG_ENGINE`` or ``local``)."""
    name = (name or os.environ.get("UFG_ENGINE") or "local").strip().lower()
    if name == "local":
        return LocalEngine(workers)
    if name == "ray":
        return RayEngine(address)
    raise EngineError(f"unknown engine {name!r}: use one of {', '.join(ENGINES)}", code="unknown_engine")
