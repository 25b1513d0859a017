"""Integrity under concurrency and crashes, on SQLite and PostgreSQL.

- 8 threads capturing and reviewing at once: no lost or duplicated rows, review history consistent with versions.
- Two reviewers deciding the same grasp version: exactly one wins, the other gets ConflictError.
- A writer process killed with SIGKILL in the middle of a batch: no partial grasp, every committed one is there.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from collections import Counter

import numpy as np
import sqlalchemy as sa

from annotation_db import queries as q
from annotation_db.engine import session_scope
from annotation_db.models import Grasp, Review
from annotation_db.synthetic import seed_library, synthetic_records
from server.errors import ConflictError

pytest_plugins = ("pg",)

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_eight_threads_capture_and_review(db_engine):
    with session_scope(db_engine) as s:
        lib = seed_library(s, categories={"mug": 3, "bottle": 2})
    captures_per_thread, capturers, reviewers = 20, 4, 4
    errors: list[BaseException] = []
    conflicts = Counter()
    wins = Counter()
    done_capturing = threading.Event()
    start = threading.Barrier(capturers + reviewers)

    def capture(worker: int) -> None:
        rng = np.random.default_rng(worker)
        try:
            start.wait()
            for i, rec in enumerate(synthetic_records(rng, lib, captures_per_thread, status="pending")):
                rec["meta"] = {"tag": f"{worker}:{i}"}
                with session_scope(db_engine) as s:
                    q.add_grasp(s, rec, annotator=lib.annotator)
        except BaseException as exc:  # noqa: BLE001  (reported by the main thread)
            errors.append(exc)

    def review(worker: int) -> None:
        rng = np.random.default_rng(100 + worker)
        try:
            start.wait()
            rounds = 0
            while not done_capturing.is_set() or rounds < 3:
                rounds += 1
                with session_scope(db_engine, readonly=True) as s:
                    page = q.list_grasps(s, hand="shadow", limit=30)
                    snapshot = [(g.id, g.version) for g in page.items]
                for gid, version in snapshot:
                    decision = "accept" if rng.random() < 0.7 else "reject"
                    try:
                        with session_scope(db_engine) as s:
                            q.review_grasp(s, gid, lib.reviewer, decision, version, note=f"w{worker}")
                        wins[worker] += 1
                    except ConflictError:
                        conflicts[worker] += 1
                time.sleep(0.01)
        except BaseException as exc:  # noqa: BLE001
            errors.append(exc)

    threads = [threading.Thread(target=capture, args=(w,)) for w in range(capturers)]
    threads += [threading.Thread(target=review, args=(w,)) for w in range(reviewers)]
    for t in threads:
        t.start()
    for t in threads[:capturers]:
        t.join(timeout=120)
    done_capturing.set()
    for t in threads[capturers:]:
        t.join(timeout=120)
    assert not any(t.is_alive() for t in threads)
    assert not errors, errors

    with session_scope(db_engine, readonly=True) as s:
        tags = [g.meta["tag"] for g in s.scalars(sa.select(Grasp))]
        assert len(tags) == capturers * captures_per_thread
        assert len(set(tags)) == len(tags)
        assert set(tags) == {f"{w}:{i}" for w in range(capturers) for i in range(captures_per_thread)}
        reviews = s.execute(sa.select(Review.grasp_id, Review.grasp_version, Review.decision)).all()
        assert len(reviews) == sum(wins.values()) > 0
        assert sum(conflicts.values()) > 0, "reviewers competing on the same grasps must hit conflicts"
        per_grasp = Counter(r.grasp_id for r in reviews)
        for g in s.scalars(sa.select(Grasp)):
            assert g.version == 1 + per_grasp.get(g.id, 0)
            versions = sorted(r.grasp_version for r in reviews if r.grasp_id == g.id)
            assert versions == list(range(1, g.version))
            if g.version > 1:
                last = max((r for r in reviews if r.grasp_id == g.id), key=lambda r: r.grasp_version)
                assert g.status == ("accepted" if last.decision == "accept" else "rejected")
            else:
                assert g.status == "pending"


def test_review_conflict_exactly_one_wins(db_engine):
    with session_scope(db_engine) as s:
        lib = seed_library(s, categories={"mug": 1})
        grasp = q.add_grasp(s, next(synthetic_records(np.random.default_rng(0), lib, 1, status="pending")))
        gid, version = grasp.id, grasp.version
        q.create_user(s, "rev2", "reviewer")
    barrier = threading.Barrier(2)
    outcomes: dict[str, str] = {}

    def decide(user_name: str, decision: str) -> None:
        with session_scope(db_engine, readonly=True) as s:
            user = q.get_user(s, user_name)
        barrier.wait(timeout=30)
        with session_scope(db_engine) as s:
            try:
                q.review_grasp(s, gid, user, decision, version, note=user_name)
                outcomes[user_name] = "won"
            except ConflictError as exc:
                outcomes[user_name] = f"conflict: {exc}"

    threads = [threading.Thread(target=decide, args=("rev", "accept")),
               threading.Thread(target=decide, args=("rev2", "reject"))]  # fmt: skip
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=60)
    assert sorted(v.split(":")[0] for v in outcomes.values()) == ["conflict", "won"]
    winner = next(k for k, v in outcomes.items() if v == "won")
    with session_scope(db_engine) as s:
        g = q.get_grasp(s, gid)
        assert g.version == 2 and g.status == ("accepted" if winner == "rev" else "rejected")
        history = q.grasp_reviews(s, gid)
        assert [(r.note, r.grasp_version) for r in history] == [(winner, 1)]
        # The loser reloads and decides again: history keeps both decisions.
        loser = "rev2" if winner == "rev" else "rev"
        q.review_grasp(s, gid, q.get_user(s, loser), "accept", g.version, note="second look")
    with session_scope(db_engine, readonly=True) as s:
        assert [r.grasp_version for r in q.grasp_reviews(s, gid)] == [1, 2]
        assert q.get_grasp(s, gid).status == "accepted"
        annotator = q.get_user(s, "ann")
        try:
            q.review_grasp(s, gid, annotator, "reject", 3)
        except q.ForbiddenError:
            pass
        else:
            raise AssertionError("an annotator must not review")


WRITER = r"""
import sys, time
import numpy as np
from annotation_db.engine import make_engine, session_scope
from annotation_db import queries as q
from annotation_db.synthetic import Library, synthetic_records

url, batch = sys.argv[1], int(sys.argv[2])
engine = make_engine(url)
with session_scope(engine) as s:
    ann = q.get_user(s, "ann")
    lib = Library("shadow", list(q.get_hand(s, "shadow").joint_names), list(q.get_hand(s, "shadow").actuator_names),
                  ["mug_00", "mug_01"], ann, ann, ann)
rng = np.random.default_rng(0)
for b in range(1000):
    with session_scope(engine) as s:
        for i, rec in enumerate(synthetic_records(rng, lib, batch)):
            rec["meta"] = {"batch": b, "i": i}
            q.add_grasp(s, rec)
            if b == 3 and i == batch // 2:
                print("MID", b, flush=True)
                time.sleep(60)
    print("COMMITTED", b, flush=True)
"""


def test_writer_killed_mid_batch_leaves_no_partial_grasp(db_engine, db_url):
    with session_scope(db_engine) as s:
        seed_library(s, categories={"mug": 2})
    env = {**os.environ, "PYTHONPATH": REPO + os.pathsep + os.environ.get("PYTHONPATH", "")}
    proc = subprocess.Popen([sys.executable, "-c", WRITER, db_url, "25"], stdout=subprocess.PIPE, text=True, env=env,
                            cwd=REPO)  # fmt: skip
    committed = []
    try:
        for line in proc.stdout:
            word, batch = line.split()
            if word == "COMMITTED":
                committed.append(int(batch))
            elif word == "MID":
                os.kill(proc.pid, signal.SIGKILL)
                break
    finally:
        proc.kill()
        proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL
    assert committed == [0, 1, 2]
    deadline = time.monotonic() + 30
    while True:  # PostgreSQL notices the dead client and rolls its transaction back
        with session_scope(db_engine, readonly=True) as s:
            metas = [g.meta for g in s.scalars(sa.select(Grasp))]
        if len(metas) == 75 or time.monotonic() > deadline:
            break
        time.sleep(0.2)
    assert sorted((m["batch"], m["i"]) for m in metas) == [(b, i) for b in committed for i in range(25)]
    with session_scope(db_engine) as s:
        for g in s.scalars(sa.select(Grasp)):  # every stored row decodes completely
            rec = q.grasp_to_record(g)
            assert rec["joint_values"].shape == (24,) and rec["base_quat_wxyz"].shape == (4,)
        # The database is writable again (no stale lock left by the killed writer).
        q.create_user(s, "after_crash", "annotator")
