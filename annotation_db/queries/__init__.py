"""Repository functions: everything the server, the CLI and the importers do to the database.

One facade over one module per concern, so ``from annotation_db import queries`` and ``queries.add_grasp(...)``
work as they always did:

- :mod:`~annotation_db.queries.users`: users, API tokens, roles
- :mod:`~annotation_db.queries.audit`: the audit log
- :mod:`~annotation_db.queries.files`: the file store's registry
- :mod:`~annotation_db.queries.hands`: robot hands and what uses them
- :mod:`~annotation_db.queries.calibrations`: JAM/RTJ calibrations (the one home of a calibration)
- :mod:`~annotation_db.queries.objects`: objects and categories
- :mod:`~annotation_db.queries.sessions`: annotation sessions
- :mod:`~annotation_db.queries.grasps`: storing grasps (``server.grasp.record.GraspRecord`` in)
- :mod:`~annotation_db.queries.listing`: reading grasps (``GraspRecord`` out), filters, counts
- :mod:`~annotation_db.queries.review`: review decisions and lift verdicts

Every function takes an open :class:`sqlalchemy.orm.Session` (from :func:`annotation_db.engine.session_scope`, one
transaction) and leaves committing to it, so a capture, a review or an import is all-or-nothing. Bad input raises a
:class:`server.errors.UserError` subclass; a stale row version raises :class:`server.errors.ConflictError`.
"""

from __future__ import annotations

from annotation_db.queries.audit import audit, list_audit
from annotation_db.queries.calibrations import (
    activate_calibration,
    active_calibration,
    add_calibration,
    calibration_of,
    get_calibration,
    import_calibration_files,
    list_calibrations,
    move_calibration_arrays,
    refresh_calibration_cache,
    save_calibration,
)
from annotation_db.queries.files import store_file, verify_files
from annotation_db.queries.grasps import (
    CONTACT_COLUMNS,
    GraspRecordError,
    add_grasp,
    add_grasps,
    as_grasp_record,
    grasp_row,
    insert_grasp,
    insert_grasps,
)
from annotation_db.queries.hands import (
    LibraryUsage,
    get_hand,
    library_usage,
    list_hands,
    register_hand,
    register_hand_folder,
)
from annotation_db.queries.listing import (
    SOURCE_GROUPS,
    Page,
    annotators_with,
    get_grasp,
    grasp_counts,
    grasp_filter,
    grasp_record,
    grasp_to_record,
    grasps_by_id,
    joined_grasps,
    list_grasps,
    proposal_counts,
    source_groups,
    stored_contact_parts,
)
from annotation_db.queries.objects import (
    get_object,
    get_or_create_category,
    list_categories,
    list_objects,
    register_object,
)
from annotation_db.queries.review import (
    accept_template,
    grasp_reviews,
    reject_own_grasp,
    review_grasp,
    store_capture_verdict,
    store_lift_result,
)
from annotation_db.queries.sessions import create_session, end_session
from annotation_db.queries.users import (
    TOKEN_BYTES,
    USER_NAME,
    AuthError,
    ForbiddenError,
    authenticate,
    create_user,
    get_user,
    hash_token,
    issue_token,
    list_users,
    require_role,
    revoke_tokens,
)
from server.errors import ConflictError, NotFoundError, UserError

__all__ = [
    "CONTACT_COLUMNS", "SOURCE_GROUPS", "TOKEN_BYTES", "USER_NAME", "AuthError", "ConflictError",
    "ForbiddenError", "GraspRecordError", "LibraryUsage", "NotFoundError", "Page", "UserError",
    "accept_template", "activate_calibration", "active_calibration", "add_calibration", "add_grasp",
    "add_grasps", "annotators_with", "as_grasp_record", "audit", "authenticate", "calibration_of",
    "create_session", "create_user", "end_session", "get_calibration", "get_grasp", "get_hand", "get_object",
    "get_or_create_category", "get_user", "grasp_counts", "grasp_filter", "grasp_record", "grasp_reviews",
    "grasp_row", "grasp_to_record", "grasps_by_id", "hash_token", "import_calibration_files", "insert_grasp",
    "insert_grasps", "issue_token", "joined_grasps", "library_usage", "list_audit", "list_calibrations",
    "list_categories", "list_grasps",
    "list_hands", "list_objects", "list_users", "move_calibration_arrays", "proposal_counts",
    "refresh_calibration_cache",
    "register_hand", "register_hand_folder", "register_object", "reject_own_grasp", "require_role",
    "review_grasp", "revoke_tokens", "save_calibration", "source_groups", "store_capture_verdict",
    "store_file", "store_lift_result", "stored_contact_parts", "verify_files",
]  # fmt: skip
