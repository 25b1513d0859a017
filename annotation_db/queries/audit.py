"""The audit log: one entry per action, in the same transaction as the action.

Part of :mod:`annotation_db.queries` (import from there).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import sqlalchemy as sa
from sqlalchemy.orm import Session

from annotation_db.models import (
    AuditEntry,
    User,
)

# --------------------------------------------------------------------------------------------------- audit


def audit(
    session: Session,
    actor: User | int | None,
    action: str,
    target_type: str = "",
    target_id: Any = "",
    detail: Mapping[str, Any] | None = None,
) -> AuditEntry:
    """Append one audit-log entry (same transaction as the action it records)."""
    actor_id = actor.id if isinstance(actor, User) else actor
    entry = AuditEntry(
        actor_id=actor_id,
        action=action,
        target_type=target_type,
        target_id=str(target_id),
        detail=dict(detail or {}),
    )
    session.add(entry)
    session.flush()
    return entry


def list_audit(
    session: Session, action: str | None = None, limit: int = 100, offset: int = 0
) -> list[AuditEntry]:
    query = sa.select(AuditEntry).order_by(AuditEntry.id.desc()).limit(limit).offset(offset)
    if action:
        query = query.where(AuditEntry.action == action)
    return list(session.scalars(query))
