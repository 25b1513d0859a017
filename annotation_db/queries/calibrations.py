"""Calibrations of a hand (JAM's W blocks + b, RTJ's J): versioned rows, one active per hand.

Part of :mod:`annotation_db.queries` (import from there).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import sqlalchemy as sa
from sqlalchemy.orm import Session

from annotation_db.models import (
    Calibration,
    Hand,
    User,
)
from annotation_db.queries.audit import audit
from annotation_db.queries.hands import get_hand
from server.errors import ConflictError, NotFoundError, UserError

# --------------------------------------------------------------------------------------------------- calibrations


def add_calibration(
    session: Session,
    hand: Hand | str,
    payload: Mapping[str, Any],
    *,
    version: int | None = None,
    sample_count: int = 0,
    residual: float | None = None,
    author: User | None = None,
    activate: bool = False,
) -> Calibration:
    """Store a calibration (JAM's W blocks + b, RTJ's J; ``payload`` = the Calibration JSON). ``version`` defaults
    to the next free one for the hand."""
    hand = get_hand(session, hand) if isinstance(hand, str) else hand
    if version is None:
        version = (
            session.scalar(sa.select(sa.func.max(Calibration.version)).where(Calibration.hand_id == hand.id))
            or 0
        ) + 1
    if version < 1:
        raise UserError(
            "calibration versions start at 1 (0 is the built-in default mapping)", code="bad_version"
        )
    exists = session.scalar(
        sa.select(Calibration.id).where(Calibration.hand_id == hand.id, Calibration.version == version)
    )
    if exists is not None:
        raise ConflictError(f"hand {hand.name!r} already has calibration version {version}")
    cal = Calibration(
        hand_id=hand.id,
        version=version,
        payload=dict(payload),
        sample_count=int(sample_count),
        residual=None if residual is None else float(residual),
        author_id=author.id if author else None,
    )
    session.add(cal)
    session.flush()
    audit(session, author, "calibration.add", "hand", hand.id, {"hand": hand.name, "version": version})
    if activate:
        activate_calibration(session, hand, version, actor=author)
    return cal


def activate_calibration(
    session: Session, hand: Hand | str, version: int, actor: User | None = None
) -> Calibration:
    """Make ``version`` the hand's one active calibration (the others are deactivated in the same transaction)."""
    hand = get_hand(session, hand) if isinstance(hand, str) else hand
    cal = session.scalar(
        sa.select(Calibration).where(Calibration.hand_id == hand.id, Calibration.version == version)
    )
    if cal is None:
        raise NotFoundError(f"hand {hand.name!r} has no calibration version {version}")
    session.execute(
        sa.update(Calibration)
        .where(Calibration.hand_id == hand.id, Calibration.active.is_(True), Calibration.id != cal.id)
        .values(active=False)
    )
    session.execute(sa.update(Calibration).where(Calibration.id == cal.id).values(active=True))
    session.refresh(cal)
    audit(session, actor, "calibration.activate", "hand", hand.id, {"hand": hand.name, "version": version})
    return cal


def list_calibrations(session: Session, hand: Hand | str) -> list[Calibration]:
    hand = get_hand(session, hand) if isinstance(hand, str) else hand
    return list(
        session.scalars(
            sa.select(Calibration).where(Calibration.hand_id == hand.id).order_by(Calibration.version)
        )
    )


def active_calibration(session: Session, hand: Hand | str) -> Calibration | None:
    hand = get_hand(session, hand) if isinstance(hand, str) else hand
    return session.scalar(
        sa.select(Calibration).where(Calibration.hand_id == hand.id, Calibration.active.is_(True))
    )
