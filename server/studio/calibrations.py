"""The studio's calibrations (JAM's W blocks + b, RTJ's J): one home, the database, with the arrays in its file store.

:class:`CalibrationBook` is the one reader and writer: the calibration routes (``server/api/routes/calibrations.py``,
``hands.py``), ``ufg calibrate fit|auto|show|activate|check`` and ``ufg retarget`` (``server/cli/retarget.py``) and
the viewer go through it, and :func:`install` makes it the process's calibration source
(``server.retarget.calibration.use_calibration_source``), so the live sessions' ``Retargeter.for_hand(desc)`` and
the scripted grasps of the generator read the active calibration from the same rows. Rows are
``annotation_db.queries.calibrations`` (the payload JSON without arrays, the arrays an ``.npz`` in the
content-addressed file store).

Two file forms remain, neither a source:

- legacy calibration files (``<data>/calibrations/<hand>/v<N>.json`` + ``active.json``, what ``ufg calibrate``
  wrote before) are adopted once by :func:`adopt_legacy_files` (``open_studio`` calls it): every version the
  database lacks becomes a row (audit ``calibration.import``), inline arrays of older rows move to the file store
  (audit ``calibration.arrays_moved``), and ``<store>/.in-database`` marks the folder adopted, so it is never read
  again;
- after every write the book rewrites that folder as a snapshot of the rows, for processes that hold no database
  connection (the generator's spawned workers read it through ``server.retarget.calibration``'s file readers).
"""

from __future__ import annotations

import json
import logging
import os
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from datetime import UTC, datetime
from pathlib import Path
from typing import TYPE_CHECKING

import sqlalchemy as sa
from sqlalchemy.engine import Engine
from sqlalchemy.orm import Session

from annotation_db import queries
from annotation_db.engine import session_scope
from annotation_db.filestore import FileStore
from annotation_db.models import Calibration as CalibrationRow
from annotation_db.models import Hand, User
from server.errors import ConflictError, UserError
from server.retarget.calibration import Calibration, calibration_source, use_calibration_source
from server.retarget.errors import CalibrationNotFoundError
from server.studio.core import ensure_hand

if TYPE_CHECKING:
    from server.core.config import Settings

log = logging.getLogger(__name__)

ADOPTED_MARK = ".in-database"


class CalibrationBook:
    """The calibrations of the studio's database ``engine`` (arrays in ``files``); ``snapshot``: the folder
    rewritten from the rows after each write (None: none). Hand names are calibration names
    (``server.retarget.calibration.calibration_hand``: a mirrored ``<hand>_left`` shares its source's)."""

    def __init__(self, engine: Engine, files: FileStore, snapshot: str | Path | None = None) -> None:
        self.engine = engine
        self.files = files
        self.snapshot = None if snapshot is None else Path(snapshot)

    @classmethod
    def for_settings(cls, engine: Engine, settings: Settings) -> CalibrationBook:
        return cls(engine, FileStore(settings.file_store), settings.calibration_store)

    @contextmanager
    def _read(self) -> Iterator[Session]:
        with session_scope(self.engine, readonly=True) as s:
            yield s

    @staticmethod
    def _hand(s: Session, hand: str) -> Hand | None:
        return s.scalar(sa.select(Hand).where(Hand.name == hand))

    # -- reads (the CalibrationSource protocol) -----------------------------------------------------------------
    def versions(self, hand: str) -> list[int]:
        with self._read() as s:
            row = self._hand(s, hand)
            return [] if row is None else [c.version for c in queries.list_calibrations(s, row)]

    def active_version(self, hand: str) -> int:
        with self._read() as s:
            row = self._hand(s, hand)
            cal = None if row is None else queries.active_calibration(s, row)
            return cal.version if cal is not None else 0

    def load(self, hand: str, version: int) -> Calibration:
        with self._read() as s:
            row = self._hand(s, hand)
            if row is None:
                raise CalibrationNotFoundError(f"hand {hand!r} has no calibration version {version} (versions: none)")
            return queries.calibration_of(queries.get_calibration(s, row, version), self.files)

    def active(self, hand: str) -> Calibration | None:
        with self._read() as s:
            row = self._hand(s, hand)
            cal = None if row is None else queries.active_calibration(s, row)
            return None if cal is None else queries.calibration_of(cal, self.files)

    def listing(self, hand: str) -> list[tuple[int, bool, Calibration]]:
        """(version, active, calibration) of every version of ``hand``, ascending."""
        with self._read() as s:
            row = self._hand(s, hand)
            rows = [] if row is None else queries.list_calibrations(s, row)
            return [(c.version, bool(c.active), queries.calibration_of(c, self.files)) for c in rows]

    # -- writes -------------------------------------------------------------------------------------------------
    def save(self, calibration: Calibration, *, actor_id: int | None = None, activate: bool = False) -> int:
        """Keep ``calibration`` under the hand's next free version (set on it and returned); ``activate``: make it
        the active one, in the same transaction."""
        with session_scope(self.engine) as s:
            author = None if actor_id is None else s.get(User, actor_id)
            row = ensure_hand(s, calibration.hand, self.files)
            queries.save_calibration(s, row, calibration, author=author, activate=activate, files=self.files)
        self.write_snapshot(calibration.hand)
        return int(calibration.version)

    def activate(self, hand: str, version: int, *, actor_id: int | None = None) -> int:
        """Make ``version`` the hand's active calibration (0: back to the description's mapping)."""
        with session_scope(self.engine) as s:
            actor = None if actor_id is None else s.get(User, actor_id)
            queries.activate_calibration(s, ensure_hand(s, hand, self.files), int(version), actor=actor)
        self.write_snapshot(hand)
        return int(version)

    def write_snapshot(self, hand: str) -> None:
        """Rewrite ``snapshot/<hand>/`` from the rows: every version's ``v<N>.json`` and ``active.json`` (files
        replaced atomically; the snapshot is derived, never read back by the studio)."""
        if self.snapshot is None or (self.snapshot.is_dir() and not (self.snapshot / ADOPTED_MARK).is_file()):
            return  # a legacy folder not adopted yet is left as it is until adopt_legacy_files reads it
        if not self.snapshot.is_dir():
            self.snapshot.mkdir(parents=True)
            _mark(self.snapshot)
        folder = self.snapshot / hand
        folder.mkdir(parents=True, exist_ok=True)
        active = 0
        for version, is_active, cal in self.listing(hand):
            _replace(folder / f"v{version}.json", cal.to_json())
            active = version if is_active else active
        _replace(folder / "active.json", json.dumps({"version": active, "snapshot_of": "database"}) + "\n")


def _mark(folder: Path) -> None:
    stamp = datetime.now(UTC).isoformat(timespec="seconds")
    _replace(folder / ADOPTED_MARK, f"the calibrations of this folder are in the database (adopted {stamp}); this "
                                    "folder is a snapshot written from it for processes without a database\n")


def _replace(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{threading.get_ident()}.tmp")  # two request threads may write
    tmp.write_text(text)
    tmp.replace(path)


def adopt_legacy_files(book: CalibrationBook, store: str | Path | None = None) -> dict[str, list[int]]:
    """Move every legacy calibration into the database, once (module docstring): the versions of each hand folder
    in ``store`` (default: the book's snapshot folder) the rows lack, then the inline arrays of older rows into
    the file store. Idempotent: a folder marked adopted is not read again, a second run adds nothing. A hand
    whose description is gone or whose file and row disagree is skipped with a warning (the files stay). Returns
    the versions added per hand."""
    folder = Path(store) if store is not None else book.snapshot
    added: dict[str, list[int]] = {}
    if folder is not None and folder.is_dir() and not (folder / ADOPTED_MARK).is_file():
        for sub in sorted(p for p in folder.iterdir() if p.is_dir() and not p.name.startswith(".")):
            try:  # a transaction per hand: one hand's bad files leave the others' adopted
                with session_scope(book.engine) as s:
                    row = ensure_hand(s, sub.name, book.files)
                    got = queries.import_calibration_files(s, row, folder, files=book.files, follow_active=False)
            except (ConflictError, UserError) as exc:
                log.warning("calibration files of %r not adopted: %s", sub.name, exc)
                continue
            if got:
                added[sub.name] = got
    with session_scope(book.engine) as s:
        queries.move_calibration_arrays(s, book.files)
    if folder is not None and folder.is_dir() and not (folder / ADOPTED_MARK).is_file():
        _mark(folder)
    if folder is not None and folder == book.snapshot:
        with book._read() as s:
            hands = list(s.scalars(sa.select(Hand.name).join(CalibrationRow, CalibrationRow.hand_id == Hand.id)
                                   .distinct().order_by(Hand.name)))  # fmt: skip
        for hand in hands:
            book.write_snapshot(hand)
    return added


def install(book: CalibrationBook) -> None:
    """Make ``book`` this process's calibration source (the live path, the scripted grasps read through it)."""
    use_calibration_source(book)


def uninstall(book: CalibrationBook) -> None:
    """Back to the files, if ``book`` is still the installed source (another studio in the process may have
    installed its own since)."""
    if calibration_source() is book:
        use_calibration_source(None)
