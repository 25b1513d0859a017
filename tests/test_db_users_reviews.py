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


def test_grasp_counts_agree_with_the_filtered_lists(db_engine):
    """``grasp_counts`` (one grouped query, the dashboard's) against ``list_grasps``' totals for every status, hand,
    category and annotator, on grasps of two annotators and none (imported); and for one annotator alone."""
    rng = np.random.default_rng(5)
    with session_scope(db_engine) as s:
        lib = seed_library(s, categories={"mug": 2, "bottle": 1})
        other, _ = q.create_user(s, "ann2", "annotator")
        for status, who, n in (("pending", lib.annotator, 3), ("accepted", lib.annotator, 2),
                               ("rejected", other, 2), ("pending", other, 1), ("imported", None, 2)):  # fmt: skip
            for rec in synthetic_records(rng, lib, n, status=status):
                q.add_grasp(s, rec, annotator=who)
    with session_scope(db_engine, readonly=True) as s:
        counts = q.grasp_counts(s)
        assert counts["total"] == q.list_grasps(s, limit=1).total == 10
        for status in ("pending", "accepted", "rejected", "imported"):
            assert counts["by_status"][status] == q.list_grasps(s, status=status, limit=1).total
        assert counts["by_hand"] == {lib.hand: 10}
        # the hand's lift verdicts, as the filtered lists count them
        want = {name: q.list_grasps(s, lift_passed=v, limit=1).total for name, v in (("passed", True), ("failed", False))}
        want["not_run"] = 10 - want["passed"] - want["failed"]
        assert counts["lift_by_hand"] == {lib.hand: want} and want["passed"] > 0 and want["not_run"] > 0
        for name, by in counts["lift_by_annotator"].items():  # and each annotator's
            uid = q.get_user(s, name).id
            mine = {v: q.list_grasps(s, annotator_id=uid, lift_passed=v, limit=1).total for v in (True, False)}
            assert (by["passed"], by["failed"]) == (mine[True], mine[False]), name
            assert sum(by.values()) == sum(counts["by_annotator"][name].values())
        assert set(counts["by_category"]) == {"mug", "bottle"}
        for cat, n in counts["by_category"].items():
            assert n == q.list_grasps(s, category=cat, limit=1).total
        assert counts["by_annotator"] == {
            "ann": {"pending": 3, "accepted": 2, "rejected": 0, "imported": 0},
            "ann2": {"pending": 1, "accepted": 0, "rejected": 2, "imported": 0},
        }  # the imported grasps have no annotator
        own = q.grasp_counts(s, annotator_id=other.id)
        assert own["total"] == 3 and list(own["by_annotator"]) == ["ann2"]
        assert own["by_status"] == {"pending": 1, "accepted": 0, "rejected": 2, "imported": 0}


def test_a_relift_verdict_is_stored_compare_and_set_and_counted(db_engine):
    """``store_lift_result`` (what ``ufg sim relift --apply`` writes) on both backends: a version bump and an audit
    entry, refused on a stale version; the accepted grasps whose lift test failed are counted for the dashboard and
    name their annotators for the viewer's review queue."""
    with session_scope(db_engine) as s:
        lib = seed_library(s, categories={"mug": 1})
        q.create_user(s, "ann2", "annotator")
        gid, version = _pending_grasp(s, lib)
        q.review_grasp(s, gid, lib.reviewer, "accept", version)
        other = next(synthetic_records(np.random.default_rng(2), lib, 1, status="accepted"))
        q.add_grasp(s, {**other, "lift_passed": True, "annotator": "ann2"})
    failing = {"passed": False, "translation_m": 0.07, "rotation_deg": 2.0, "params": {"height_m": 0.1},
               "reason": "object moved 7.0 cm relative to the palm (limit 5.0 cm)"}  # fmt: skip
    with session_scope(db_engine, readonly=True) as s:
        meta_before = dict(q.get_grasp(s, gid).meta)
    with session_scope(db_engine) as s:
        with pytest.raises(ConflictError, match="changed since"):
            q.store_lift_result(s, gid, version, failing)  # the review moved it on
        q.store_lift_result(s, gid, version + 1, failing, detail={"mujoco": "x"})
    with session_scope(db_engine, readonly=True) as s:
        g = q.get_grasp(s, gid)
        assert (g.lift_passed, g.lift_translation_m, g.version, g.status) == (False, 0.07, version + 2, "accepted")
        # the reason goes with the verdict, the rest of meta stays
        assert g.meta == {**meta_before, "lift_reason": failing["reason"]}
        entry = q.list_audit(s, action="grasp.relift")[0]
        assert entry.target_id == str(gid) and entry.detail["after"]["passed"] is False
        assert entry.detail["mujoco"] == "x" and entry.detail["params"] == {"height_m": 0.1}
        assert q.grasp_counts(s)["accepted_lift_failed"] == 1
        assert q.annotators_with(s, status="accepted", lift_passed=False) == ["ann"]
        assert q.annotators_with(s, status="accepted") == ["ann", "ann2"]
        assert q.annotators_with(s, status="pending") == []
