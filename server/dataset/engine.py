"""One engine for batch work: run :func:`server.dataset.judge.run_candidate` tasks locally or on a Ray cluster.

:class:`Engine` has one method, :meth:`Engine.map`: the results of a list of tasks, in task order. Tasks travel in
chunks of one (hand, object) pair, so a worker builds that scene once (workers keep their compiled scenes).

- ``local`` (the default): ``workers`` processes (a ``spawn`` pool; the candidate's execution steps MuJoCo from
  Python, which holds the GIL, so threads would not use a second core); ``workers=1`` runs in this process.
- ``ray``: the same function as a Ray task per chunk, on the cluster at ``address`` (``--ray-address``,
  ``UFG_RAY_ADDRESS``: ``auto``, ``ray://host:10001``; ``local`` starts a local one). The workers get this checkout
  on ``PYTHONPATH`` and the studio's ``UFG_*`` settings. A chunk whose worker died is retried by Ray
  (``max_retries``), so a killed worker loses nothing. No Ray installed or no cluster reachable is a clear error,
  never a silent fallback to local.

Each result is the same whichever engine ran it: the candidate is a pure function of its task (seeded generator,
deterministic MuJoCo on one thread).

Public: :class:`Engine`, :class:`LocalEngine`, :class:`RayEngine`, :func:`make_engine`, :class:`EngineError`.
"""

from __future__ import annotations

import multiprocessing
import os
import socket
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any, Protocol

from server.dataset.judge import run_candidate
from server.errors import UserError

REPO_ROOT = Path(__file__).resolve().parents[2]
ENGINES = ("local", "ray")


class EngineError(UserError):
    code = "engine"


def run_chunk(tasks: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Run tasks one after the other in this process (the unit an engine sends to a worker)."""

    return [run_candidate(t) for t in tasks]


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

    def map(self, tasks: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
        if not tasks:
            return []
        if self.workers == 1:
            return run_chunk(list(tasks))
        if self._pool is None:
            self._pool = ProcessPoolExecutor(self.workers, mp_context=multiprocessing.get_context("spawn"))
        out: list[dict[str, Any]] = []
        for part in self._pool.map(run_chunk, _chunks(tasks, self.workers)):
            out.extend(part)
        return out

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(cancel_futures=True)
            self._pool = None


class RayEngine:
    """Chunks as Ray tasks on the cluster at ``address`` (see the module docstring)."""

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
        self._remote = ray.remote(max_retries=3)(run_chunk)

    def map(self, tasks: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
        if not tasks:
            return []
        refs = [self._remote.remote(c) for c in _chunks(tasks, self.workers)]
        out: list[dict[str, Any]] = []
        for part in self._ray.get(refs):
            out.extend(part)
        return out

    def close(self) -> None:
        pass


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
