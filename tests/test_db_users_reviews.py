"""Users and reviews: validated user names; an annotator withdrawing their own pending grasp (one compare-and-set)."""

from __future__ import annotations

import numpy as np
import pytest

from annotation_db import queries as q
from annotation_db.engine import session_scope
from annotation_db.synthetic import seed_library, synthetic_records
from server.errors import ConflictError

pytest_plugins = ("pg",)


def _pending_grasp(s, lib):
    rec = next(synthetic_records(np.random.default_rng(1), lib, 1, status="pending"))
    g = q.add_grasp(s, rec, annotator=lib.annotator)
    return g.id, g.version


def test_annotator_rejects_own_pending_grasp_with_history(db_engine):
    with session_scope(db_engine) as s:
        lib = seed_library(s, categories={"mug": 1})
        gid, version = _pending_grasp(s, lib)
    with session_scope(db_engine) as s:
        q.reject_own_grasp(s, gid, q.get_user(s, "ann"), version, note="bad capture")
    with session_scope(db_engine, readonly=True) as s:
        g = q.get_grasp(s, gid)
        assert (g.status, g.version) == ("rejected", version + 1)
        assert [(r.decision, r.note) for r in q.grasp_reviews(s, gid)] == [("reject", "bad capture")]


def test_reject_own_refuses_others_grasps_decided_grasps_and_stale_versions(db_engine):
    with session_scope(db_engine) as s:
        lib = seed_library(s, categories={"mug": 1})
        q.create_user(s, "ann2", "annotator")
        gid, version = _pending_grasp(s, lib)
    with session_scope(db_engine) as s, pytest.raises(q.ForbiddenError, match="not yours"):
        q.reject_own_grasp(s, gid, q.get_user(s, "ann2"), version)
    with session_scope(db_engine) as s, pytest.raises(ConflictError, match="changed since"):
        q.reject_own_grasp(s, gid, q.get_user(s, "ann"), version + 5)
    with session_scope(db_engine) as s:
        q.review_grasp(s, gid, q.get_user(s, "rev"), "accept", version)
    with session_scope(db_engine) as s, pytest.raises(ConflictError, match="not pending"):
        q.reject_own_grasp(s, gid, q.get_user(s, "ann"), version + 1)
    with session_scope(db_engine, readonly=True) as s:
        g = q.get_grasp(s, gid)
        assert g.status == "accepted" and [r.decision for r in q.grasp_reviews(s, gid)] == ["accept"]


@pytest.mark.parametrize("name", ["bad name!", "a/b", "-lead", "x" * 65, "émile"])
def test_user_names_are_validated(db_engine, name):
    with session_scope(db_engine) as s, pytest.raises(q.UserError, match="bad user name"):
        q.create_user(s, name, "annotator")


def test_a_review_shows_in_grasps_the_same_transaction_already_loaded(db_engine):
    """review_grasp is a compare-and-set UPDATE past the ORM: grasps the session had loaded (a listing) must show
    the new status and version when read again in that transaction, not the ones from before."""
    with session_scope(db_engine) as s:
        lib = seed_library(s, categories={"mug": 3})
        q.add_grasps(
            s, synthetic_records(np.random.default_rng(2), lib, 6, status="pending"), annotator=lib.annotator
        )
    with session_scope(db_engine) as s:
        listed = q.list_grasps(s, status="pending", limit=100).items
        reviewer = q.get_user(s, "rev")
        for g in listed:
            q.review_grasp(s, g.id, reviewer, "accept", g.version, note="ok")
        assert {(g.status, g.version) for g in listed} == {("accepted", 2)}
        again = q.list_grasps(s, status="accepted", limit=100)
        assert again.total == len(listed) == 6 and all(g.status == "accepted" for g in again.items)
        own = q.add_grasp(
            s, next(synthetic_records(np.random.default_rng(3), lib, 1, status="pending")), lib.annotator
        )
        q.reject_own_grasp(s, own.id, q.get_user(s, "ann"), own.version, note="take back")
        assert (own.status, own.version) == ("rejected", 2)
