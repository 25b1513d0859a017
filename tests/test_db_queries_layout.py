"""annotation_db.queries is one facade over one module per concern (issue 26): each module stays small and the
facade still exports every name the single ``queries.py`` did."""

from __future__ import annotations

import importlib
import pkgutil
from pathlib import Path

from annotation_db import queries

MAX_LINES = 400

# Every public name of annotation_db/queries.py before the split (3de160a), plus the errors it re-exported.
OLD_NAMES = (
    "CONTACT_COLUMNS", "TOKEN_BYTES", "AuthError", "ForbiddenError", "GraspRecordError", "hash_token", "USER_NAME",
    "create_user", "issue_token", "revoke_tokens", "authenticate", "get_user", "list_users", "require_role",
    "audit", "list_audit", "store_file", "verify_files", "LibraryUsage", "library_usage", "register_hand",
    "get_hand", "list_hands", "add_calibration", "activate_calibration", "list_calibrations", "active_calibration",
    "get_or_create_category", "register_object", "list_objects", "list_categories", "get_object",
    "create_session", "end_session", "grasp_row", "add_grasp", "add_grasps", "get_grasp", "grasps_by_id",
    "review_grasp", "accept_template", "reject_own_grasp", "store_lift_result", "store_capture_verdict",
    "grasp_reviews", "Page", "SOURCE_GROUPS", "source_groups", "grasp_filter", "joined_grasps", "list_grasps",
    "grasp_counts", "proposal_counts", "annotators_with", "stored_contact_parts", "grasp_to_record",
    "register_hand_folder", "UserError", "NotFoundError", "ConflictError",
)  # fmt: skip


def test_every_queries_module_stays_small():
    folder = Path(queries.__file__).parent
    sizes = {p.name: len(p.read_text().splitlines()) for p in sorted(folder.glob("*.py"))}
    assert len(sizes) >= 9, sizes
    assert {name: n for name, n in sizes.items() if n > MAX_LINES} == {}


def test_facade_exports_everything_the_old_module_did():
    assert len(OLD_NAMES) == len(set(OLD_NAMES)) == 60
    assert sorted(set(OLD_NAMES) - set(queries.__all__)) == []
    assert all(getattr(queries, name, None) is not None for name in queries.__all__)
    assert len(queries.__all__) == len(set(queries.__all__))
    # each exported definition lives in exactly one of the modules (a facade, not a second copy)
    for info in pkgutil.iter_modules(queries.__path__):
        module = importlib.import_module(f"annotation_db.queries.{info.name}")
        for name, value in vars(module).items():
            if name in queries.__all__ and getattr(value, "__module__", None) == module.__name__:
                assert getattr(queries, name) is value
