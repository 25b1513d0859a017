"""Capture: the live session's current MuJoCo state -> a pending grasp with its lift test, stored in one transaction.

Steps: (1) under the session lock, snapshot the state of the newest accepted frame (joints, palm pose, actuator
targets u, contacts, force closure + epsilon, the human keypoints and K2J angles that drove it); (2) build the
``GraspRecord`` (``server.sim.capture.record_from_state``) and store it with status ``pending``, annotator and session id
(``annotation_db.queries.insert_grasp``: one INSERT, the reply built from what it wrote, :func:`store_capture`);
(3) the lift test (``server.sim.lift_test`` with the server's ``UFG_LIFT_*``
settings: by default a 10 cm lift over 1 s, 1 s hold, judged relative to the palm) of the captured state runs in a
lift worker process (``server.studio.lifts``, ``UFG_LIFT_WORKERS``), off the process that serves the streams; its
verdict (and the disturbance test's after a passing lift test, ``UFG_CAPTURE_DISTURBANCE``) is written to the row
and sent on the session's stream when it comes. The reply is sent only after the
commit (an acknowledged capture is on disk), before the verdict (``lift_state`` ``pending``) unless the caller
asks to wait. ``UFG_LIFT_WORKERS=0``: the lift test runs here, before the commit, as it used to.
"""

from __future__ import annotations

import copy
import dataclasses
import time
import weakref
from types import SimpleNamespace
from typing import TYPE_CHECKING, Any, cast

import sqlalchemy as sa
from sqlalchemy.engine import Engine

from annotation_db.engine import json_dumps, json_loads, session_scope
from annotation_db.models import Grasp, GraspObject, Hand
from annotation_db.queries import (
    ForbiddenError,
    add_grasp,
    get_grasp,
    get_hand,
    get_object,
    get_user,
    grasp_to_record,
    insert_grasp,
)
from server.errors import ConflictError
from server.grasp import GraspRecord
from server.human.k2j import HUMAN_JOINT_NAMES
from server.sim import lift_test
from server.sim.capture import record_from_state, record_palm_world, restore_record
from server.sim.contacts import functional_contacts
from server.sim.lift_jobs import disturbance_verdict, fingerprint
from server.studio.auth import CurrentUser
from server.studio.lifts import LiftJob, publish, verdict_message
from server.studio.views import grasp_detail

if TYPE_CHECKING:
    from server.studio.sessions import LiveSession
    from server.studio.state import StudioState


class NoFrameError(ConflictError):
    code = "no_frame"


def capture_grasp(
    app_state: StudioState, live: LiveSession, user: CurrentUser, note: str = "", wait: bool = False
) -> dict[str, Any]:
    """Store the live session's current grasp as a pending grasp of ``user``; returns the stored grasp (API view).

    With lift workers (``app_state.lifts``, ``UFG_LIFT_WORKERS`` > 0) the grasp is committed with ``lift_state``
    ``pending`` and its lift test sent to a worker; ``wait=True`` returns only once the verdict is stored (the
    reply then holds it, as inline). Without (0, or an app state without a runner), the lift test runs here,
    before the commit."""
    runner = getattr(app_state, "lifts", None)
    inline = runner is None or runner.inline
    live.touch()
    with live.lock:
        last = live.last_good
        if last is None:
            raise NoFrameError(f"session {live.id} has no accepted keypoint frame yet: stream a hand first")
        pipeline = live.pipeline
        state, contacts, quality = pipeline.snapshot()
        frame, result = last.frame, last.result
    params = app_state.settings.lift_params()
    disturb = app_state.settings.capture_disturbance_params()
    started = time.perf_counter()
    lift = lift_test(pipeline.scene, state, params) if inline else None
    disturbance = None if lift is None else disturbance_verdict(pipeline.scene, state, lift.passed, disturb)
    record = record_from_state(
        pipeline.scene,
        state,
        contacts,
        quality=quality,
        lift=lift,
        source="capture",
        calibration_version=live.calibration_version,
        human_keypoints=frame.keypoints.astype(float),
        human_angles=None if result.angles is None else result.angles.astype(float),
        human_angle_names=list(HUMAN_JOINT_NAMES) if result.angles is not None else [],
        handedness=frame.handedness,
        annotator=user.name,
        meta={
            "seq": frame.seq,
            "keypoint_frame": frame.frame,
            "note": note,
            "lift_reason": "" if lift is None else lift.reason,
            "lift_state": "done" if inline else "pending",
            "functional": functional_contacts(contacts),
            **({"disturbance": disturbance} if disturbance is not None else {}),
            **({"fixes": live.fixes} if getattr(live, "fixes", None) else {}),
        },
    )
    engine = app_state.engine
    grasp_id, view = store_capture(engine, live, record, user)
    if inline:
        if lift is not None:
            verdict = {**lift.to_dict(), "disturbance": disturbance}
            message = verdict_message(grasp_id, 1, verdict, "", time.perf_counter() - started)
            publish(getattr(app_state, "sessions", None), live.id, message)
        return view
    scene = pipeline.scene
    prints = scene.__dict__.setdefault("_lift_fingerprint", [])  # once per session scene
    if not prints:
        prints.append(fingerprint(scene.model))
    task = {"hand": live.hand, "object": live.object, "table": bool(scene.table), "state": copy.deepcopy(state),
            "params": params, "fingerprint": prints[0], "disturbance": disturb}  # fmt: skip
    job = LiftJob(grasp_id=grasp_id, session_id=live.id, task=task)
    if runner is None:  # not inline: there is a runner
        raise RuntimeError("a queued lift test without a lift runner")
    runner.submit(job)
    if not wait:
        return view  # the acknowledged capture, as committed: pending
    job.done.wait(WAIT_S)
    with session_scope(engine, readonly=True) as s:
        return grasp_detail(get_grasp(s, grasp_id))


@dataclasses.dataclass(frozen=True)
class _SessionRows:
    """The rows a live session's captures name, read at its first capture (detached, their columns loaded)."""

    hand: Hand
    obj: GraspObject
    category: str | None


_ROWS: weakref.WeakKeyDictionary[Any, _SessionRows] = weakref.WeakKeyDictionary()
_JSON_COLUMNS = tuple(c.name for c in Grasp.__table__.columns if isinstance(c.type, sa.JSON))


def store_capture(engine: Engine, live: LiveSession, record: GraspRecord, user: CurrentUser) -> tuple[int, dict]:
    """Store a capture's record as ``user``'s grasp of ``live``'s session in one transaction; returns its id and its
    API view (``replies.GraspDetail``), built from the values just written, not read back.

    The hand and object rows are read at a session's first capture and kept (a session's scene is built once, of
    one hand and object); the annotator is the signed-in user (their id): the transaction is one INSERT. A hand,
    object or user removed meanwhile fails its foreign key: the capture then goes the long way
    (``annotation_db.queries.add_grasp``), which says which is missing (404) or stores it."""
    rows = _ROWS.get(live)
    try:
        with session_scope(engine) as s:
            if rows is None:
                hand, obj = get_hand(s, record.hand), get_object(s, record.object_name)
                rows = _SessionRows(hand, obj, obj.category.name if obj.category else None)
            grasp_id, row = insert_grasp(s, record, rows.hand, rows.obj, annotator_id=user.id, session_id=live.id)
    except sa.exc.IntegrityError:
        _ROWS.pop(live, None)
        with session_scope(engine) as s:
            grasp = add_grasp(s, record, annotator=get_user(s, user.id), session_id=live.id)
            return grasp.id, grasp_detail(grasp)
    _ROWS[live] = rows
    return grasp_id, stored_view(row, grasp_id, rows, user.name)


def stored_view(row: dict[str, Any], grasp_id: int, rows: _SessionRows, annotator: str) -> dict[str, Any]:
    """:func:`server.studio.views.grasp_detail` of the grasp row ``insert_grasp`` wrote, as reading it back would
    give it: its JSON columns through the database's own JSON text and back, its arrays decoded from the blobs
    written (``tests/test_capture_lift_async.py`` checks it equals ``GET /api/grasps/{id}``)."""
    stored = dict(row)
    for name in _JSON_COLUMNS:
        stored[name] = json_loads(json_dumps(row[name]))
    category = None if rows.category is None else SimpleNamespace(name=rows.category)
    grasp = SimpleNamespace(**stored, id=grasp_id, hand=SimpleNamespace(name=rows.hand.name),
                            object=SimpleNamespace(name=rows.obj.name, category=category),
                            annotator=SimpleNamespace(name=annotator), reviewer=None)  # fmt: skip
    return grasp_detail(cast(Grasp, grasp))


class FixMismatchError(ConflictError):
    code = "fix_mismatch"


def grasp_to_fix(engine: Engine, user: CurrentUser, grasp_id: int, hand: str, obj: str) -> dict[str, Any]:
    """The stored grasp (typically a model proposal) a new live session of ``hand`` on ``obj`` corrects: one the
    user may see (their own, or any for a reviewer; else 403), of that hand and object (else 409 ``fix_mismatch``).
    Its record (``GraspRecord`` fields) with ``id``."""
    with session_scope(engine, readonly=True) as s:
        grasp = get_grasp(s, int(grasp_id))
        if not user.at_least("reviewer") and grasp.annotator_id != user.id:
            raise ForbiddenError(f"grasp {grasp_id} is another annotator's")
        if grasp.hand.name != hand or grasp.object.name != obj:
            raise FixMismatchError(
                f"grasp {grasp_id} is of {grasp.hand.name} on {grasp.object.name}: start the session with that hand "
                f"and object to correct it (not {hand} on {obj})"
            )
        rec = grasp_to_record(grasp)
        rec["id"] = grasp.id
        return rec


def start_from_grasp(live: LiveSession, record: dict[str, Any]) -> None:
    """Put ``live``'s simulation at the stored grasp (``record``): its palm pose relative to the object (at its home
    pose, held by the annotation weld as in every live session), joints and actuator targets. The annotator's own
    hand takes over with the first keypoint frame; every capture of the session names the grasp it corrects
    (``meta.fixes``)."""
    rec = dict(record)
    rec["meta"] = {k: v for k, v in (rec.get("meta") or {}).items() if k != "object_pose"}  # the object at home
    with live.lock:
        scene = live.pipeline.scene
        _, state = restore_record(scene, GraspRecord.from_dict(rec, strict=False), settle_s=0.0)
        live.pipeline.session.restore(dataclasses.replace(state, object_held=True))
        # the tracked hand takes over from the grasp: its first palm anchored there, a few frames blended
        R, T = record_palm_world(scene, rec)
        live.pipeline.start_at(R, T, state.u)
        live.fixes = int(record["id"])


WAIT_S = 120.0
"""The longest a ``wait=true`` capture waits for its verdict before it replies with the grasp as it is then."""
