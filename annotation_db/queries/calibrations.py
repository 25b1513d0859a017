"""Calibrations of a hand (JAM's W blocks + b, RTJ's J): versioned rows, one active per hand.

The database is a calibration's one home: a row per version, its ``active`` flag the hand's active one. With a
file store (``files``: :class:`annotation_db.filestore.FileStore`, what the studio and the CLI always pass) the
row's ``payload`` is the ``ufg-calibration`` JSON of ``server.retarget.calibration.Calibration`` without its
arrays, and ``payload["arrays"]`` names the content-addressed ``.npz`` in the file store that holds them (every
block's ``W`` and ``b``, RTJ's ``J``; a ``files`` row registers it). A row written without a file store (an older
studio, migration 0005) holds the arrays inline; :func:`calibration_of` reads both, and
:func:`move_calibration_arrays` moves inline ones into the file store (``server.studio.calibrations`` does at
start-up, audited). The calibration files (``<data>/calibrations/<hand>/v<N>.json`` + ``active.json``) are an
export/import form only: :func:`import_calibration_files` reads a folder of them in (migration 0005 and the
studio's start-up adopt every legacy one, once), ``cache`` writes them. This module calls into
``server.retarget.calibration`` for the JSON form, never the reverse.

Part of :mod:`annotation_db.queries` (import from there).
"""

from __future__ import annotations

import io
import zipfile
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import sqlalchemy as sa
from sqlalchemy.orm import Session

from annotation_db.filestore import FileStore
from annotation_db.models import (
    Calibration,
    Hand,
    User,
)
from annotation_db.queries.audit import audit
from annotation_db.queries.files import store_file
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

# --------------------------------------------------------------------------------------------------- arrays

ARRAYS_MEDIA_TYPE = "application/x-npz"


def _npz_bytes(arrays: Mapping[str, np.ndarray]) -> bytes:
    """An ``.npz`` (``np.load`` reads it) whose bytes depend on the arrays alone (fixed member dates, sorted
    names), so one calibration's arrays are one file in the content-addressed store however often they are
    written."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_STORED) as zf:
        for name in sorted(arrays):
            member = io.BytesIO()
            np.save(member, np.ascontiguousarray(arrays[name], dtype="<f8"), allow_pickle=False)
            zf.writestr(zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0)), member.getvalue())
    return buf.getvalue()


def split_arrays(payload: Mapping[str, Any]) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """A calibration JSON without its arrays, and the arrays by name (``W/<finger>``, ``b/<finger>``, ``J``)."""
    meta = {k: v for k, v in payload.items() if k not in ("blocks", "J")}
    arrays: dict[str, np.ndarray] = {}
    meta["blocks"] = {}
    for finger, block in (payload.get("blocks") or {}).items():
        meta["blocks"][finger] = {k: v for k, v in block.items() if k not in ("W", "b")}
        arrays[f"W/{finger}"] = np.asarray(block["W"], dtype=float)
        arrays[f"b/{finger}"] = np.asarray(block.get("b", [0.0] * len(block["robot"])), dtype=float)
    meta["J"] = None
    if payload.get("J") is not None:
        arrays["J"] = np.asarray(payload["J"], dtype=float)
        meta["J"] = "arrays"
    return meta, arrays


def _join_arrays(payload: Mapping[str, Any], files: FileStore | None) -> dict[str, Any]:
    """The full calibration JSON of a row: inline already, or its arrays read back from the file store."""
    ref = payload.get("arrays")
    if not ref:
        return dict(payload)
    if files is None:
        raise UserError("this calibration keeps its arrays in the file store: pass the store to read it",
                        code="file_store")  # fmt: skip
    with np.load(io.BytesIO(files.read(str(ref["sha256"]))), allow_pickle=False) as npz:
        arrays = {name: npz[name] for name in npz.files}
    full = {k: v for k, v in payload.items() if k != "arrays"}
    full["blocks"] = {
        finger: {**block, "W": arrays[f"W/{finger}"].tolist(), "b": arrays[f"b/{finger}"].tolist()}
        for finger, block in (payload.get("blocks") or {}).items()
    }
    full["J"] = arrays["J"].tolist() if "J" in arrays else None
    return full


def _stored_payload(session: Session, payload: Mapping[str, Any], files: FileStore | None, name: str) -> dict:
    """The row's payload for a calibration JSON: its arrays put in the file store (a ``files`` row) when there
    is one, inline without."""
    if files is None or payload.get("arrays"):
        return dict(payload)
    meta, arrays = split_arrays(payload)
    stored = store_file(session, files, _npz_bytes(arrays), name=name, media_type=ARRAYS_MEDIA_TYPE)
    meta["arrays"] = {"sha256": stored.sha256, "format": "npz"}
    return meta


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
    files: FileStore | None = None,
) -> Calibration:
    """Store a calibration (JAM's W blocks + b, RTJ's J; ``payload`` = the Calibration JSON). ``version`` defaults
    to the next free one for the hand; with ``files`` the arrays go to the file store (module docstring)."""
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
        payload=_stored_payload(session, payload, files, f"calibration-{hand.name}-v{version}.npz"),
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
    session: Session,
    hand: Hand | str,
    version: int,
    actor: User | None = None,
    cache: str | Path | None = None,
    files: FileStore | None = None,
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
        _files().write_calibration(calibration_of(cal, files), cache)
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


def calibration_of(row: Calibration, files: FileStore | None = None) -> _files_module.Calibration:
    """A stored calibration as ``server.retarget.calibration.Calibration`` (the JAM W blocks + b, the RTJ J), with
    the row's version; ``files``: the file store its arrays are in (not needed for a row that holds them inline)."""
    cal = _files().Calibration.from_dict(_join_arrays(row.payload, files))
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
    files: FileStore | None = None,
) -> Calibration:
    """Keep a new calibration: a row under the next free version (above any the file ``cache`` holds too, so a
    file written outside the database is never shadowed), set on ``calibration.version``; ``files``: its arrays
    go to the file store; with ``cache`` its ``v<N>.json`` (and, with ``activate``, ``active.json``) are written
    before the caller commits."""
    hand = get_hand(session, hand) if isinstance(hand, str) else hand
    taken = session.scalar(sa.select(sa.func.max(Calibration.version)).where(Calibration.hand_id == hand.id)) or 0
    if cache is not None:
        taken = max([taken, *_files().list_calibrations(hand.name, cache)])
    calibration.version = taken + 1
    row = add_calibration(session, hand, calibration.to_dict(), version=calibration.version,
                          sample_count=calibration.sample_count, residual=calibration.joint_rms, author=author,
                          files=files)  # fmt: skip
    if cache is not None:
        _files().write_calibration(calibration, cache)
    if activate:
        activate_calibration(session, hand, row.version, actor=author, cache=cache, files=files)
    return row


def import_calibration_files(
    session: Session,
    hand: Hand | str,
    store: str | Path,
    actor: User | None = None,
    files: FileStore | None = None,
    follow_active: bool = True,
) -> list[int]:
    """Read the calibration files of ``hand`` in ``store`` (the import form) into rows: every version the database
    does not hold yet, under the same number (``files``: their arrays into the file store). Returns the versions
    added (audit ``calibration.import``); the version the files' ``active.json`` names (0 included) becomes the
    active one (``follow_active=False``: only when a version was added, so a second import of the same folder
    changes nothing). A version the database holds with another payload is :class:`ConflictError`."""
    hand = get_hand(session, hand) if isinstance(hand, str) else hand
    held = {c.version: c for c in list_calibrations(session, hand)}
    added = []
    for version in _files().list_calibrations(hand.name, store):
        cal = _files().load_calibration(hand.name, version, store)
        if version in held:
            if calibration_of(held[version], files).to_dict() != cal.to_dict():
                raise ConflictError(f"hand {hand.name!r} calibration {version}: the file and the database differ")
            continue
        payload = _stored_payload(session, cal.to_dict(), files, f"calibration-{hand.name}-v{version}.npz")
        session.add(Calibration(hand_id=hand.id, version=version, payload=payload,
                                sample_count=int(cal.sample_count), residual=cal.joint_rms))  # fmt: skip
        added.append(version)
    session.flush()
    if added:
        audit(session, actor, "calibration.import", "hand", hand.id, {"hand": hand.name, "versions": added})
    chosen = _files().chosen_version(hand.name, store)  # None: the files never chose one
    current = active_calibration(session, hand)
    if (follow_active or added) and chosen is not None and chosen != (current.version if current else 0):
        activate_calibration(session, hand, chosen, actor=actor)
    return added


def move_calibration_arrays(session: Session, files: FileStore, actor: User | None = None) -> list[tuple[str, int]]:
    """Move the arrays of every row that holds them inline (an older studio, migration 0005) into the file
    store; idempotent. Returns the (hand, version) pairs moved (audit ``calibration.arrays_moved`` per hand)."""
    moved: dict[int, list[int]] = {}
    names: dict[int, str] = {}
    for row in session.scalars(sa.select(Calibration).order_by(Calibration.hand_id, Calibration.version)):
        if row.payload.get("arrays") or "blocks" not in row.payload:
            continue  # already in the file store, or not a calibration JSON at all (a test's toy payload)
        hand = session.get(Hand, row.hand_id)
        assert hand is not None
        row.payload = _stored_payload(session, row.payload, files, f"calibration-{hand.name}-v{row.version}.npz")
        moved.setdefault(hand.id, []).append(row.version)
        names[hand.id] = hand.name
    session.flush()
    for hand_id, versions in moved.items():
        audit(session, actor, "calibration.arrays_moved", "hand", hand_id, {"hand": names[hand_id], "versions": versions})
    return [(names[h], v) for h, vs in moved.items() for v in vs]


def refresh_calibration_cache(
    session: Session, hand: Hand | str, cache: str | Path, files: FileStore | None = None
) -> list[int]:
    """Write the file cache's missing pieces from the rows (a new machine, a restored database): every row's
    ``v<N>.json`` the cache lacks, and ``active.json`` when the cache has none. Returns the versions written."""
    hand = get_hand(session, hand) if isinstance(hand, str) else hand
    module = _files()
    have = set(module.list_calibrations(hand.name, cache))
    written = []
    for row in list_calibrations(session, hand):
        if row.version not in have:
            module.write_calibration(calibration_of(row, files), cache)
            written.append(row.version)
    if module.chosen_version(hand.name, cache) is None:
        current = active_calibration(session, hand)
        module.activate_calibration(hand.name, current.version if current else 0, cache)
    return written
