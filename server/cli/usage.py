"""Before an admin removes a hand or an object from the library: does the studio's database still use it?

A grasp keeps its hand's and object's names, not their models: removing the folder of one that grasps (or a live
session) use leaves the reviewer unable to pose those grasps and the lift test unable to re-run them. ``ufg hands
remove`` and ``ufg objects remove`` therefore ask :func:`check_removable` first, which refuses (exit 2) with the
counts unless ``--force``. A data folder with no database yet, or one never migrated, uses nothing.

Public: :func:`check_removable`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

import sqlalchemy as sa

from annotation_db.engine import DatabaseError, check_migrated, make_engine, session_scope
from annotation_db.queries import library_usage
from server.core.config import get_settings
from server.errors import ConflictError


def check_removable(
    kind: Literal["hand", "object"], name: str, force: bool = False, db_url: str | None = None
):
    """Raise :class:`ConflictError` (code ``in_use``) when the studio database (``db_url``, default the settings')
    has grasps or sessions not ended of hand/object ``name``, unless ``force``; returns the usage found (None: no
    database).
    """

    url = db_url or get_settings().db_url
    parsed = sa.engine.make_url(url)
    if parsed.get_backend_name() == "sqlite" and not (parsed.database and Path(parsed.database).is_file()):
        return None  # no studio database here yet (connecting would create an empty one)
    engine = make_engine(url)
    try:
        check_migrated(engine)
        with session_scope(engine) as s:
            usage = library_usage(s, **{"hand" if kind == "hand" else "obj": name})
    except DatabaseError as exc:
        if exc.code == "not_migrated" or force:
            return None  # nothing registered yet / removing anyway
        raise
    finally:
        engine.dispose()
    if usage.needs_model and not force:
        raise ConflictError(
            f"{kind} {name!r} is used by {usage.text()} in the studio database: the reviewer poses stored grasps "
            f"and live sessions simulate with its model. Remove it anyway with --force",
            code="in_use",
        )
    return usage
