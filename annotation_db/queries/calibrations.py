"""Calibrations of a hand (JAM's W blocks + b, RTJ's J): versioned rows, one active per hand.

The database is a calibration's one home: a row per version (``payload``: the ``ufg-calibration`` JSON of
``server.retarget.calibration.Calibration``, arrays included), its ``active`` flag the hand's active one. The
calibration files (``<data>/calibrations/<hand>/v<N>.json`` + ``active.json``) are their export/import form and the
live path's cache: :func:`save_calibration` and :func:`activate_calibration` write them (``cache``: the folder) in
the same transaction as the row, :func:`import_calibration_files` reads a folder of them in (migration 0005 moved
every existing one). This module calls into ``server.retarget.calibration`` for the file form, never the reverse.

Part of :mod:`annotation_db.queries` (import from there).
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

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

if TYPE_CHECKING:
    from server.retarget import calibration as _files_module


def _files() -> Any:
    """``server.retarget.calibration`` (the file form), imported when a calibration is read or written: it loads
    scipy (``import server.retarget.calibration`` alone: 2.0 s on the shared dev machine), which the rest of the
    database layer does without (``tests/test_db_storage.py`` checks it)."""
    from server.retarget import calibration

    return calibration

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
    session: Session, hand: Hand | str, version: int, actor: User | None = None, cache: str | Path | None = None
) -> Calibration | None:
    """Make ``version`` the hand's one active calibration (the others are deactivated in the same transaction);
    ``0``: none, back to the hand description's own mapping (returns None). A version the database does not hold
    is :class:`NotFoundError`. ``cache``: also point the file cache's ``active.json`` at it (writing its
    ``v<N>.json`` from the row when the cache lacks it)."""
    hand = get_hand(session, hand) if isinstance(hand, str) else hand
    if version == 0:
        session.execute(
            sa.update(Calibration).where(Calibration.hand_id == hand.id, Calibration.active.is_(True))
            .values(active=False)
        )  # fmt: skip
        audit(session, actor, "calibration.activate", "hand", hand.id, {"hand": hand.name, "version": 0})
        if cache is not None:
            _files().activate_calibration(hand.name, 0, cache, by=actor.name if actor else "")
        return None
    cal = session.scalar(
        sa.select(Calibration).where(Calibration.hand_id == hand.id, Calibration.version == version)
    )
    if cal is None:
        have = [c.version for c in list_calibrations(session, hand)]
        raise NotFoundError(f"hand {hand.name!r} has no calibration version {version} (versions: {have or 'none'})")
    session.execute(
        sa.update(Calibration)
        .where(Calibration.hand_id == hand.id, Calibration.active.is_(True), Calibration.id != cal.id)
        .values(active=False)
    )
    session.execute(sa.update(Calibration).where(Calibration.id == cal.id).values(active=True))
    session.refresh(cal)
    audit(session, actor, "calibration.activate", "hand", hand.id, {"hand": hand.name, "version": version})
    if cache is not None:
        _files().write_calibration(calibration_of(cal), cache)
        _files().activate_calibration(hand.name, version, cache, by=actor.name if actor else "")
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


def calibration_of(row: Calibration) -> _files_module.Calibration:
    """A stored calibration as ``server.retarget.calibration.Calibration`` (the JAM W blocks + b, the RTJ J), with
    the row's version."""
    cal = _files().Calibration.from_dict(row.payload)
    cal.version = row.version
    return cal


def get_calibration(session: Session, hand: Hand | str, version: int) -> Calibration:
    hand = get_hand(session, hand) if isinstance(hand, str) else hand
    row = session.scalar(
        sa.select(Calibration).where(Calibration.hand_id == hand.id, Calibration.version == int(version))
    )
    if row is None:
        have = [c.version for c in list_calibrations(session, hand)]
        raise NotFoundError(f"hand {hand.name!r} has no calibration version {version} (versions: {have or 'none'})")
    return row


def save_calibration(
    session: Session,
    hand: Hand | str,
    calibration: _files_module.Calibration,
    *,
    author: User | None = None,
    activate: bool = False,
    cache: str | Path | None = None,
) -> Calibration:
    """Keep a new calibration: a row under the next free version (above any the file ``cache`` holds too, so a
    file written outside the database is never shadowed), set on ``calibration.version``; with ``cache`` its
    ``v<N>.json`` (and, with ``activate``, ``active.json``) are written before the caller commits."""
    hand = get_hand(session, hand) if isinstance(hand, str) else hand
    taken = session.scalar(sa.select(sa.func.max(Calibration.version)).where(Calibration.hand_id == hand.id)) or 0
    if cache is not None:
        taken = max([taken, *_files().list_calibrations(hand.name, cache)])
    calibration.version = taken + 1
    row = add_calibration(session, hand, calibration.to_dict(), version=calibration.version,
                          sample_count=calibration.sample_count, residual=calibration.joint_rms, author=author)  # fmt: skip
    if cache is not None:
        _files().write_calibration(calibration, cache)
    if activate:
        activate_calibration(session, hand, row.version, actor=author, cache=cache)
    return row


def import_calibration_files(
    session: Session, hand: Hand | str, store: str | Path, actor: User | None = None
) -> list[int]:
    """Read the calibration files of ``hand`` in ``store`` (the import form) into rows: every version the database
    does not hold yet, under the same number, and the files' active one made active. Returns the versions added
    (audit ``calibration.import``); the version the files' ``active.json`` names (0 included) becomes the active
    one. A version the database holds with another payload is :class:`ConflictError`."""
    hand = get_hand(session, hand) if isinstance(hand, str) else hand
    held = {c.version: c for c in list_calibrations(session, hand)}
    added = []
    for version in _files().list_calibrations(hand.name, store):
        cal = _files().load_calibration(hand.name, version, store)
        if version in held:
            if calibration_of(held[version]).to_dict() != cal.to_dict():
                raise ConflictError(f"hand {hand.name!r} calibration {version}: the file and the database differ")
            continue
        session.add(Calibration(hand_id=hand.id, version=version, payload=cal.to_dict(),
                                sample_count=int(cal.sample_count), residual=cal.joint_rms))  # fmt: skip
        added.append(version)
    session.flush()
    if added:
        audit(session, actor, "calibration.import", "hand", hand.id, {"hand": hand.name, "versions": added})
    chosen = _files().chosen_version(hand.name, store)  # None: the files never chose one
    current = active_calibration(session, hand)
    if chosen is not None and chosen != (current.version if current else 0):
        activate_calibration(session, hand, chosen, actor=actor)
    return added


def refresh_calibration_cache(session: Session, hand: Hand | str, cache: str | Path) -> list[int]:
    """Write the file cache's missing pieces from the rows (a new machine, a restored database): every row's
    ``v<N>.json`` the cache lacks, and ``active.json`` when the cache has none. Returns the versions written."""
    hand = get_hand(session, hand) if isinstance(hand, str) else hand
    files = _files()
    have = set(files.list_calibrations(hand.name, cache))
    written = []
    for row in list_calibrations(session, hand):
        if row.version not in have:
            files.write_calibration(calibration_of(row), cache)
            written.append(row.version)
    if files.chosen_version(hand.name, cache) is None:
        current = active_calibration(session, hand)
        files.activate_calibration(hand.name, current.version if current else 0, cache)
    return written
