"""Proposal runs in the background (``POST /api/proposals`` with ``background: true``), polled for their progress.

A run's request is checked first, in the request (its errors answer at once, nothing started); then a thread runs
:func:`server.studio.proposals.propose` with a progress callback, and ``GET /api/proposals/jobs/{id}`` reports
``{id, status: running|done|failed, judged, n, items, reply, error}``: ``items`` the proposals judged so far, each
added as soon as its verdict is in (unranked and not stored yet; ``?since=K`` gives those after the first ``K``), so
a page shows the first proposal while the others are judged; ``reply`` the ranked, stored list once done. Jobs live
in this server process's memory (the newest :data:`KEEP` are kept): the proposals themselves are stored grasps, the
job only their progress.

A run asked for with ``session`` (a live session of the annotator's own, :func:`session_progress`) also reports on
that session's stream, so the page streaming it needs no poll: one ``{"proposals": {"job", "status", "judged",
"of", "stored", "held"}}`` message as each proposal is judged (``status`` ``judging``), then one when they are stored
(``done``, ``stored`` = ``of``) or when the run failed (``failed``, ``error`` its code, nothing stored)
(:class:`StreamProgress`). ``job`` is the background job's id, null for a run answered in its request.
"""

from __future__ import annotations

import itertools
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from typing import Any

from annotation_db.queries import ForbiddenError
from server.errors import NotFoundError, UserError
from server.studio.auth import CurrentUser

__all__ = ["KEEP", "ProposalJobs", "StreamProgress", "progress_message", "session_progress"]

KEEP = 200

Run = Callable[[Callable[[int, int], None] | None, Callable[..., None] | None], dict[str, Any]]
"""A run: ``run(progress(judged, n), on_item(item, verdict))`` -> the reply (either callback may be None)."""

StatusFor = Callable[[UserError], int]
"""What a failed run reports as its ``status`` (an HTTP status, chosen by the adapter)."""


class ProposalJobs:
    """The background proposal runs of this process. ``status_for``: the status a failed run's ``UserError``
    reports (the HTTP adapter passes ``server.api.errors.status_for``; 400 without one)."""

    def __init__(self, status_for: StatusFor | None = None) -> None:
        self._status_for = status_for or (lambda _exc: 400)
        self._jobs: OrderedDict[int, dict[str, Any]] = OrderedDict()
        self._ids = itertools.count(1)
        self._lock = threading.Lock()

    def start(self, owner_id: int, n: int, run: Run, stream: StreamProgress | None = None) -> dict[str, Any]:
        """Run ``run(progress, on_item)`` (which returns the reply) in a thread; the new job's view. ``stream``:
        the run's progress is also sent on a live session's stream (:func:`session_progress`)."""
        job: dict[str, Any] = {"id": next(self._ids), "owner_id": owner_id, "status": "running", "judged": 0, "n": n,
               "items": [], "reply": None, "error": None, "started_at": time.time(), "finished_at": None}  # fmt: skip
        if stream is not None:
            stream.job_id = job["id"]

        def progress(done: int, total: int) -> None:
            job["judged"] = done
            if stream is not None:
                stream.judged(done, total)

        def on_item(item: dict[str, Any], _verdict: Any = None) -> None:
            job["items"].append(item)  # list.append is atomic: a poll sees a prefix

        def work() -> None:
            try:
                job["reply"] = run(progress, on_item)
                job["status"] = "done"
            except UserError as exc:
                job["error"] = {"code": exc.code, "message": str(exc), "status": self._status_for(exc)}
                job["status"] = "failed"
            except Exception as exc:  # noqa: BLE001 (a bug: the job says so rather than hanging as running)
                job["error"] = {"code": "internal", "message": f"internal error ({type(exc).__name__})",
                                "status": 500}  # fmt: skip
                job["status"] = "failed"
            finally:
                job["finished_at"] = time.time()
            if stream is not None:
                if job["status"] == "done":
                    stream.done(job["reply"])
                else:
                    stream.failed(job["error"]["code"])

        with self._lock:
            self._jobs[job["id"]] = job
            while len(self._jobs) > KEEP:
                self._jobs.popitem(last=False)
        threading.Thread(target=work, name=f"proposals-{job['id']}", daemon=True).start()
        return self.view(job)

    def get(self, job_id: int, user: CurrentUser, since: int = 0) -> dict[str, Any]:
        """A job's view: its owner's or an admin's (another user's job is a 404, as one that does not exist);
        ``items`` from the ``since``-th judged proposal on."""
        with self._lock:
            job = self._jobs.get(int(job_id))
        if job is None or (job["owner_id"] != user.id and not user.at_least("admin")):
            raise NotFoundError(f"no proposal job {job_id} of yours (jobs live until the server restarts)")
        return self.view(job, since)

    @staticmethod
    def run_now(run: Run, stream: StreamProgress | None = None) -> dict[str, Any]:
        """Run ``run`` here (a request answered when its proposals are stored), its progress sent on ``stream``."""
        if stream is None:
            return run(None, None)
        try:
            reply = run(stream.judged, None)
        except UserError as exc:
            stream.failed(exc.code)
            raise
        except Exception:
            stream.failed("internal")
            raise
        stream.done(reply)
        return reply

    @staticmethod
    def view(job: dict[str, Any], since: int = 0) -> dict[str, Any]:
        out = {k: v for k, v in job.items() if k != "owner_id"}
        out["items"] = list(job["items"][max(0, int(since)):])
        out["since"] = max(0, int(since))
        return out


def progress_message(job_id: int | None, status: str, judged: int, n: int, stored: int = 0, held: int | None = None,
                     error: str | None = None) -> dict[str, Any]:  # fmt: skip
    """The stream's ``{"proposals": {...}}`` message (docs/api.md, beside the ``verdict`` message)."""
    body: dict[str, Any] = {"job": job_id, "status": status, "judged": int(judged), "of": int(n), "stored": int(stored),
                            "held": held}  # fmt: skip
    if error is not None:
        body["error"] = error
    return {"proposals": body}


class StreamProgress:
    """One proposal run's progress messages (:func:`progress_message`) on a live session's stream: ``publish``
    sends one (``LiveSession.publish_event``: to whoever streams the session then, its owner)."""

    def __init__(self, publish: Callable[[dict[str, Any]], None], n: int, job_id: int | None = None) -> None:
        self.publish, self.n, self.job_id = publish, int(n), job_id
        self.count = 0

    def judged(self, done: int, _total: int | None = None) -> None:
        self.count = int(done)
        self.publish(progress_message(self.job_id, "judging", done, self.n))

    def done(self, reply: dict[str, Any]) -> None:
        stored = sum(1 for item in reply.get("items", ()) if item.get("grasp_id") is not None)
        self.publish(progress_message(self.job_id, "done", self.count or self.n, self.n, stored, int(reply["held"])))

    def failed(self, code: str) -> None:
        self.publish(progress_message(self.job_id, "failed", self.count, self.n, error=code))


def session_progress(sessions: Any, session_id: int | None, user: CurrentUser, n: int) -> StreamProgress | None:
    """The progress messages of ``user``'s proposal run on their live session ``session_id`` (None: no session
    named). Checked before any work: a session that is not live is a 404, another annotator's a 403 (an admin's
    too: only the session's owner gets its proposals' progress, on the stream they feed)."""
    if session_id is None:
        return None
    live = sessions.get(session_id)  # 404 when not live
    if live.owner_id != user.id:
        raise ForbiddenError(f"session {session_id} is not yours: proposals report their progress on your own "
                             "live session's stream")  # fmt: skip

    def publish(message: dict[str, Any]) -> None:
        found = sessions.find(session_id)  # it may have been closed meanwhile: then nobody is told
        if found is not None:
            found.publish_event(message)

    return StreamProgress(publish, n)
