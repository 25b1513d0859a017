"""Captures' lift tests off the serving process: a small pool of worker processes (``app.state.lifts``).

A capture's lift test is tens of milliseconds of MuJoCo driven from Python: run in the server process it holds the
GIL beside every live session's pipeline, and each capture stalled everyone's stream (issue 33: the stream p99
tripled with a capture a second at 6 annotators). With ``UFG_LIFT_WORKERS=N`` (default 1) a capture is committed
with its lift state ``pending``, acknowledged, and its captured state sent to one of ``N`` worker processes (a
``spawn`` :class:`~concurrent.futures.ProcessPoolExecutor`, as the batch engine's local workers,
``server.dataset.engine``; started and warmed when the server starts, niced by ``UFG_LIFT_WORKER_NICE`` so the
streams win the CPU). The verdict then is written to the grasp row (its lift columns, ``meta.lift_state``
``done``; the row's version stays, so a review made meanwhile stands) by one writer thread, and published on the session's stream as a ``{"verdict": {...}}``
message (``docs/api.md``); ``GET /api/grasps/{id}`` shows it from then on (``lift_state`` ``pending`` until then).

Failures: a worker that dies (killed, out of memory, a crash in MuJoCo) breaks the pool; every verdict it held
becomes ``lift_state`` ``error`` with a message (``meta.lift_error``), the grasp stays stored, and a fresh pool
takes the next captures. Shutdown: :meth:`LiftRunner.close` waits up to ``UFG_LIFT_DRAIN_S`` for the pending
verdicts, then marks the rest ``error`` (the server stopped before them); a grasp left ``pending`` by a server that
died is marked so at the next start (:meth:`LiftRunner.recover`). An ``error`` verdict is judged again from the
stored record by ``ufg sim relift --apply``.

``UFG_LIFT_WORKERS=0``: the lift test runs inline in the request, before the commit, as before (for debugging; the
reply then holds the verdict).

Public: :class:`LiftRunner`, :func:`lift_state`.
"""

from __future__ import annotations

import logging
import math
import multiprocessing
import os
import threading
import time
from collections.abc import Iterator
from concurrent.futures import Future, ProcessPoolExecutor, ThreadPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from types import ModuleType
from typing import TYPE_CHECKING, Any

import sqlalchemy as sa
from sqlalchemy.engine import Engine

from annotation_db.engine import session_scope
from annotation_db.models import Grasp
from annotation_db.queries import store_capture_verdict
from server.errors import ConflictError, UnavailableError, UserError

if TYPE_CHECKING:
    from server.core.config import Settings
    from server.studio.sessions import SessionRegistry

log = logging.getLogger("ufg.lifts")

RELIFT_HINT = "judge it again from its stored record with `ufg sim relift --apply`"


def _lift_jobs() -> ModuleType:
    """``server.sim.lift_jobs`` (the workers' side), imported when a pool first needs it: importing ``server.sim``
    loads MuJoCo, which the light modules of the layer that import this one for :func:`lift_state`
    (``server.studio.views``, ``review``) do without (``tests/test_studio_imports.py``)."""
    from server.sim import lift_jobs

    return lift_jobs


def _learn_worker() -> ModuleType:
    """``server.learn.worker`` (sampling and planning proposals in a worker), imported when first needed, as
    :func:`_lift_jobs`."""
    from server.learn import worker

    return worker


def lift_state(meta: dict[str, Any] | None, lift_passed: bool | None) -> str:
    """A grasp's lift state: ``pending`` (its verdict not in yet), ``done`` (judged), ``error`` (the verdict could
    not be had: ``meta.lift_error`` says why) or ``none`` (never judged: an imported grasp)."""
    state = (meta or {}).get("lift_state")
    if state in ("pending", "done", "error"):
        return state
    return "none" if lift_passed is None else "done"


@dataclass
class LiftJob:
    grasp_id: int
    session_id: int | None
    task: dict[str, Any]
    submitted: float = field(default_factory=time.perf_counter)
    done: threading.Event = field(default_factory=threading.Event)
    finished: bool = False  # claimed by the one write of its verdict (under LiftRunner._lock)
    message: dict[str, Any] | None = None


class LiftRunner:
    """``workers`` lift-test processes (0: none, inline). ``start()`` spawns and warms them; ``submit(job)`` after
    the capture's commit; ``close()`` at shutdown (see the module docstring)."""

    def __init__(self, engine: Engine, sessions: SessionRegistry | None, workers: int = 1, nice: int = 5, drain_s: float = 10.0,
                 env: dict[str, str] | None = None) -> None:  # fmt: skip
        self.engine = engine
        self.sessions = sessions
        self.workers = int(workers)
        self.nice = int(nice)
        self.drain_s = float(drain_s)
        self.env = dict(env or {})
        self._lock = threading.Lock()
        self._pool: ProcessPoolExecutor | None = None
        self._pending: dict[int, LiftJob] = {}
        self._writer: ThreadPoolExecutor | None = None
        self._closed = False
        self.restarts = 0  # pools replaced after a worker died
        self.proposals_judged = 0  # model proposals judged in the workers (judge_proposals)
        self._warmed_models: set[tuple[str, str]] = set()
        self.proposals_sampled = 0  # proposal runs sampled and planned in the workers (sample_proposals)

    @property
    def inline(self) -> bool:
        return self.workers <= 0

    # -- pool -------------------------------------------------------------------------------------------------
    def _new_pool(self) -> ProcessPoolExecutor:

        return ProcessPoolExecutor(
            self.workers,
            mp_context=multiprocessing.get_context("spawn"),
            initializer=_lift_jobs().init_worker,
            initargs=(self.env, self.nice),
        )

    def start(self, warm_timeout_s: float = 120.0) -> LiftRunner:
        """Spawn the workers and wait until each has imported the simulator (so the first capture pays no start)."""
        if self.inline:
            return self

        self._writer = ThreadPoolExecutor(1, thread_name_prefix="ufg-lift-verdict")
        self._pool = self._new_pool()
        futures = [self._pool.submit(_lift_jobs().warm) for _ in range(self.workers)]
        for f in futures:
            try:
                f.result(timeout=warm_timeout_s)
            except Exception as exc:  # noqa: BLE001 (a pool that cannot start: captures say so per verdict)
                log.warning("lift workers did not warm up: %s", exc)
                break
        return self

    def pids(self) -> list[int]:
        """The worker processes' ids (for ``/api/health``-like checks and the tests)."""
        pool = self._pool
        procs = getattr(pool, "_processes", None) or {}
        return sorted(int(p) for p in list(procs))

    def warm_scene(self, hand: str, obj: str, table: bool = False) -> None:
        """Have a worker build the scene of a new live session now, not at its first capture (best effort: with
        several workers, one of them)."""
        if self.inline or self._closed:
            return

        with self._lock:
            pool = self._pool
        if pool is None:
            return
        try:
            pool.submit(_lift_jobs().warm, (hand, obj, bool(table)))
        except (BrokenProcessPool, RuntimeError):
            pass

    def warm_model(self, name: str, weights_sha256: str) -> None:
        """Have a worker import torch and load model ``name`` now (a page showing Propose), not at the first
        proposal: that costs seconds. Best effort, once per model; nothing inline."""
        key = (name, weights_sha256)
        if self.inline or self._closed or key in self._warmed_models:
            return
        with self._lock:
            pool = self._pool
        if pool is None:
            return
        self._warmed_models.add(key)
        try:
            pool.submit(_learn_worker().warm_model, name, weights_sha256)
        except (BrokenProcessPool, RuntimeError):
            self._warmed_models.discard(key)

    # -- jobs -------------------------------------------------------------------------------------------------
    def submit(self, job: LiftJob) -> LiftJob:
        """Send a committed capture's lift test to a worker; its verdict is stored and published when it comes."""

        with self._lock:
            self._pending[job.grasp_id] = job
            if self._closed:
                pool = None
            else:
                if self._pool is None:
                    self._pool = self._new_pool()
                pool = self._pool
        if pool is None:
            self._finish(job, None, "the server is shutting down: no lift test was run; " + RELIFT_HINT)
            return job
        try:
            future = pool.submit(_lift_jobs().judge, job.task)
        except (BrokenProcessPool, RuntimeError) as exc:
            self._replace(pool)
            self._finish(job, None, f"the lift worker pool was down ({exc}); " + RELIFT_HINT)
            return job
        future.add_done_callback(lambda f: self._on_done(job, pool, f))
        return job

    def _on_done(self, job: LiftJob, pool: ProcessPoolExecutor, future: Future) -> None:
        writer = self._writer
        if writer is None:
            self._result(job, pool, future)
            return
        try:
            writer.submit(self._result, job, pool, future)
        except RuntimeError:  # the writer is shut down (close() marks what is left)
            self._result(job, pool, future)

    def _result(self, job: LiftJob, pool: ProcessPoolExecutor, future: Future) -> None:
        if future.cancelled():
            self._finish(job, None, "the server shut down before the lift test ran; " + RELIFT_HINT)
            return
        exc = future.exception()
        if exc is None:
            self._finish(job, future.result(), "")
        elif isinstance(exc, BrokenProcessPool):
            self._replace(pool)
            self._finish(job, None, "the lift worker died during the lift test (killed, or out of memory): "
                                    "the grasp is stored without a verdict; " + RELIFT_HINT)  # fmt: skip
        else:
            self._finish(job, None, f"the lift test failed: {type(exc).__name__}: {exc}")

    def _replace(self, broken: ProcessPoolExecutor) -> None:
        """A worker died: the pool it broke is replaced by a fresh one (once, whoever notices first)."""
        with self._lock:
            if self._pool is not broken or self._closed:
                return
            self._pool = self._new_pool()
            self.restarts += 1
            fresh = self._pool

        try:
            fresh.submit(_lift_jobs().warm)  # the new worker starts now, not at the next capture
        except (BrokenProcessPool, RuntimeError):
            pass
        log.warning("a lift worker died: the lift pool was restarted (%d so far)", self.restarts)
        broken.shutdown(wait=False, cancel_futures=True)

    def _finish(self, job: LiftJob, lift: dict[str, Any] | None, error: str) -> None:
        """Store the verdict (or the error), publish it; exactly once per job."""
        with self._lock:
            if job.finished:
                return
            job.finished = True
        try:
            job.message = store_verdict(self.engine, job.grasp_id, lift, error, time.perf_counter() - job.submitted)
        except Exception:
            log.exception("grasp %s: storing its lift verdict failed", job.grasp_id)
        finally:
            with self._lock:
                self._pending.pop(job.grasp_id, None)
            job.done.set()
        if job.message is not None and job.session_id is not None:
            publish(self.sessions, job.session_id, job.message)

    @property
    def pending(self) -> int:
        with self._lock:
            return len(self._pending)

    # -- proposals --------------------------------------------------------------------------------------------
    def _proposal_pool(self) -> ProcessPoolExecutor:
        with self._lock:
            if self._closed:
                raise UnavailableError("the server is shutting down: ask for proposals again later",
                                       code="lift_worker")  # fmt: skip
            if self._pool is None:
                self._pool = self._new_pool()
            return self._pool

    def _proposal_error(self, exc: BaseException, pool: ProcessPoolExecutor, timeout_s: float) -> UserError:
        if isinstance(exc, _lift_jobs().SceneMismatchError):
            return ConflictError(str(exc), code="scene_changed")
        if isinstance(exc, _learn_worker().ModelChangedError):
            return ConflictError(str(exc), code="model_changed")
        if isinstance(exc, TimeoutError):
            return UnavailableError(f"the lift workers did not judge the proposals within {timeout_s:.0f} s: nothing "
                                    "was stored; ask again", code="lift_worker")  # fmt: skip
        self._replace(pool)
        return UnavailableError(f"the lift worker judging the proposals died or was down ({exc}): nothing was "
                                "stored; ask again", code="lift_worker")  # fmt: skip

    def sample_proposals(self, task: dict[str, Any], timeout_s: float = 600.0) -> dict[str, Any]:
        """Sample and plan model proposals in a worker (``server.learn.worker.sample_proposals``: torch and the
        planning off the serving process). Errors as :meth:`judge_proposals`'."""
        pool = self._proposal_pool()
        try:
            plan = pool.submit(_learn_worker().sample_proposals, task).result(timeout=timeout_s)
            with self._lock:
                self.proposals_sampled += 1
            return plan
        except (_lift_jobs().SceneMismatchError, _learn_worker().ModelChangedError, TimeoutError, BrokenProcessPool,
                RuntimeError) as exc:  # fmt: skip
            raise self._proposal_error(exc, pool, timeout_s) from None

    def judge_proposals_each(self, tasks: list[dict[str, Any]], timeout_s: float = 600.0,
                             planned: bool = True) -> Iterator[tuple[int, Any]]:  # fmt: skip
        """Judge model proposals in the workers (``server.sim.lift_jobs.judge_proposal``, one task each, beside
        the captures' lift tests; ``planned=False``: ``plan_and_judge``, sampled ones planned there first):
        ``(index, verdict)`` as each comes, the first as soon as it is judged. A worker that dies or a pool that is
        down: 503 ``lift_worker`` (nothing stored; ask again)."""
        pool = self._proposal_pool()
        futures: list[Future] = []
        fn = _lift_jobs().judge_proposal if planned else _learn_worker().plan_and_judge
        try:
            futures = [pool.submit(fn, task) for task in tasks]
            index = {f: i for i, f in enumerate(futures)}
            for f in as_completed(futures, timeout=timeout_s):
                yield index[f], f.result()
            with self._lock:
                self.proposals_judged += len(tasks)
        except (_lift_jobs().SceneMismatchError, _learn_worker().ModelChangedError, TimeoutError, BrokenProcessPool,
                RuntimeError) as exc:  # fmt: skip
            raise self._proposal_error(exc, pool, timeout_s) from None
        finally:
            for f in futures:
                f.cancel()  # an abandoned run (an error, a stopped caller) leaves no work queued

    def judge_proposals(self, tasks: list[dict[str, Any]], progress: Any = None, timeout_s: float = 600.0) -> list:
        """:meth:`judge_proposals_each` collected: the verdicts in the tasks' order; ``progress(done, n)`` as each
        comes."""
        out: list = [None] * len(tasks)
        for done, (i, verdict) in enumerate(self.judge_proposals_each(tasks, timeout_s), 1):
            out[i] = verdict
            if progress is not None:
                progress(done, len(tasks))
        return out

    # -- start and stop ---------------------------------------------------------------------------------------
    def recover(self) -> int:
        """Mark the captures a server that died left ``pending`` as ``error`` (at start, before any capture);
        returns how many."""


        with session_scope(self.engine, readonly=True) as s:
            rows = s.execute(
                sa.select(Grasp.id, Grasp.meta).where(Grasp.source == "capture", Grasp.lift_passed.is_(None))
            ).all()
        stale = [gid for gid, meta in rows if (meta or {}).get("lift_state") == "pending"]
        for gid in stale:
            store_verdict(self.engine, gid, None, "the server stopped before this capture's lift verdict; "
                                                  + RELIFT_HINT)  # fmt: skip
        if stale:
            log.warning("%d captures left without a lift verdict by the last run were marked error", len(stale))
        return len(stale)

    def close(self) -> int:
        """Stop: wait up to ``drain_s`` for the pending verdicts, then mark the rest ``error``; returns how many
        were marked so."""
        with self._lock:
            self._closed = True
            pool = self._pool
        deadline = time.monotonic() + self.drain_s
        while self.pending and time.monotonic() < deadline:
            time.sleep(0.02)
        with self._lock:
            left = list(self._pending.values())
        for job in left:
            self._finish(job, None, "the server shut down before this capture's lift verdict; " + RELIFT_HINT)
        if pool is not None:
            pool.shutdown(wait=False, cancel_futures=True)
            for proc in list((getattr(pool, "_processes", None) or {}).values()):
                if proc.is_alive():
                    proc.terminate()
        if self._writer is not None:
            self._writer.shutdown(wait=True)
        return len(left)


def store_verdict(engine: Any, grasp_id: int, lift: dict[str, Any] | None, error: str = "",
                  wait_s: float | None = None) -> dict[str, Any]:  # fmt: skip
    """Write a capture's lift verdict (or ``error``) to its row; returns the stream's ``verdict`` message."""

    with session_scope(engine) as s:
        version = store_capture_verdict(s, grasp_id, lift, error)
    return verdict_message(grasp_id, version, lift, error, wait_s)


def verdict_message(grasp_id: int, version: int, lift: dict[str, Any] | None, error: str = "",
                    wait_s: float | None = None) -> dict[str, Any]:  # fmt: skip
    """``{"verdict": {...}}``: the fields ``GET /api/grasps/{id}`` shows for the lift test (docs/api.md)."""

    def finite(x: Any) -> float | None:
        return None if x is None or not math.isfinite(float(x)) else float(x)

    body: dict[str, Any] = {
        "grasp_id": int(grasp_id),
        "version": int(version),
        "lift_state": "error" if error else "done",
        "lift_passed": None if lift is None else bool(lift["passed"]),
        "lift_translation_m": None if lift is None else finite(lift["translation_m"]),
        "lift_rotation_deg": None if lift is None else finite(lift["rotation_deg"]),
        "lift_reason": "" if lift is None else str(lift.get("reason") or ""),
        "lift_error": error,
        # the disturbance test run after a passing lift test (UFG_CAPTURE_DISTURBANCE), else None
        "disturbance": None if lift is None or lift.get("disturbance") is None else _disturbance(lift["disturbance"]),
    }
    if wait_s is not None:
        body["wait_ms"] = round(1e3 * wait_s, 3)
    return {"verdict": body}


def _disturbance(found: dict[str, Any]) -> dict[str, Any]:
    """A disturbance result for the stream (``GET /api/grasps/{id}`` shows it whole, in ``meta.disturbance``)."""
    params = found.get("params") or {}
    return {"passed": bool(found["passed"]), "reason": str(found.get("reason") or ""),
            "force_x_weight": float(params.get("force_x_weight", 0.0)),
            "translation_m": dict(found.get("translation_m") or {}),
            "rotation_deg": dict(found.get("rotation_deg") or {})}  # fmt: skip


def publish(sessions: Any, session_id: int, message: dict[str, Any]) -> None:
    """Send ``message`` to the live session's stream (nothing when the session is not live any more)."""
    live = sessions.find(session_id) if sessions is not None else None
    if live is not None:
        live.publish_event(message)


def runner_from_settings(engine: Engine, sessions: SessionRegistry, settings: Settings) -> LiftRunner:
    """The runner ``UFG_LIFT_WORKERS`` asks for; its workers get the server's ``UFG_*`` environment and data folder."""
    env = {k: v for k, v in os.environ.items() if k.startswith("UFG_")}
    env["UFG_DATA_DIR"] = str(settings.resolved_data_dir)
    return LiftRunner(engine, sessions, workers=settings.lift_workers, nice=settings.lift_worker_nice,
                      drain_s=settings.lift_drain_s, env=env)  # fmt: skip
