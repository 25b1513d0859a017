"""Proposal runs in the background (``POST /api/proposals`` with ``background: true``), polled for their progress.

A run's request is checked first, in the request (its errors answer at once, nothing started); then a thread runs
:func:`server.studio.proposals.propose` with a progress callback, and ``GET /api/proposals/jobs/{id}`` reports
``{id, status: running|done|failed, judged, n, items, reply, error}``: ``items`` the proposals judged so far, each
added as soon as its verdict is in (unranked and not stored yet; ``?since=K`` gives those after the first ``K``), so
a page shows the first proposal while the others are judged; ``reply`` the ranked, stored list once done. Jobs live in this server process's memory (the
newest :data:`KEEP` are kept): the proposals themselves are stored grasps, the job only their progress.
"""

from __future__ import annotations

import itertools
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from typing import Any

from server.errors import NotFoundError, UserError
from server.studio.auth import CurrentUser

KEEP = 200

Run = Callable[[Callable[[int, int], None], Callable[..., None]], dict[str, Any]]
"""A run: ``run(progress(judged, n), on_item(item, verdict))`` -> the reply."""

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

    def start(self, owner_id: int, n: int, run: Run) -> dict[str, Any]:
        """Run ``run(progress, on_item)`` (which returns the reply) in a thread; the new job's view."""
        job: dict[str, Any] = {"id": next(self._ids), "owner_id": owner_id, "status": "running", "judged": 0, "n": n,
               "items": [], "reply": None, "error": None, "started_at": time.time(), "finished_at": None}  # fmt: skip

        def progress(done: int, _total: int) -> None:
            job["judged"] = done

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
    def view(job: dict[str, Any], since: int = 0) -> dict[str, Any]:
        out = {k: v for k, v in job.items() if k != "owner_id"}
        out["items"] = list(job["items"][max(0, int(since)):])
        out["since"] = max(0, int(since))
        return out
