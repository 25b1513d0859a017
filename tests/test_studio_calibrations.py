"""Calibrations have one home (issue 26): the database rows, their arrays an ``.npz`` in the content-addressed file
store, read and written through ``server.studio.calibrations.CalibrationBook``; legacy calibration files are
adopted once (audited) and the folder becomes a snapshot written from the rows; the book is the process's
calibration source, so ``Retargeter.for_hand`` reads the same rows. A real SQLite file, no server.
"""

from __future__ import annotations

import io
import json

import numpy as np
import pytest
import sqlalchemy as sa

from annotation_db import queries as q
from annotation_db.engine import make_engine, session_scope
from annotation_db.filestore import FileStore
from annotation_db.migrate import upgrade
from annotation_db.models import AuditEntry, StoredFile
from annotation_db.models import Calibration as Row
from server.retarget import calibration as files
from server.retarget.calibration import calibration_source
from server.retarget.mapping import FingerBlock
from server.retarget.retargeter import Retargeter
from server.robots import load_hand
from server.studio.calibrations import ADOPTED_MARK, CalibrationBook, adopt_legacy_files, install, uninstall


def _calibration(scale: float, note: str) -> files.Calibration:
    """A JAM calibration of the bundled Inspire hand: its own index block with W scaled, and an RTJ J."""
    desc = load_hand("inspire")
    b = desc.mapping["index"]
    block = FingerBlock(list(b.human), list(b.robot), np.asarray(b.W) * scale, np.asarray(b.b) + 0.01)
    return files.Calibration(hand="inspire", blocks={"index": block}, sample_count=5, author="ada", note=note,
                             J=np.asarray(desc.coupling, dtype=float), joint_names=list(desc.joint_names),
                             actuator_names=list(desc.actuator_names), created_at="2026-12-25T10:00:00+00:00")  # fmt: skip


@pytest.fixture()
def book(tmp_path):
    engine = make_engine(f"sqlite:///{tmp_path / 'ufg.sqlite3'}")
    upgrade(engine)
    yield CalibrationBook(engine, FileStore(tmp_path / "files"), tmp_path / "calibrations")
    engine.dispose()


def _actions(book, action: str) -> list[dict]:
    with session_scope(book.engine, readonly=True) as s:
        return [e.detail for e in s.scalars(sa.select(AuditEntry).where(AuditEntry.action == action))]


def test_the_file_store_holds_the_arrays_and_the_row_the_rest(book):
    cal = _calibration(0.5, "half")
    assert book.save(cal, activate=True) == 1
    with session_scope(book.engine, readonly=True) as s:
        row = s.scalar(sa.select(Row))
        payload = row.payload
        stored = s.get(StoredFile, payload["arrays"]["sha256"])
        assert stored is not None and stored.media_type == "application/x-npz"
    assert "W" not in payload["blocks"]["index"] and "b" not in payload["blocks"]["index"]
    assert payload["blocks"]["index"]["robot"] == cal.blocks["index"].robot and payload["note"] == "half"
    with np.load(io.BytesIO(book.files.read(payload["arrays"]["sha256"]))) as npz:
        np.testing.assert_array_equal(npz["W/index"], cal.blocks["index"].W)
        np.testing.assert_array_equal(npz["J"], cal.J)
    back = book.load("inspire", 1)
    assert back.to_dict() == cal.to_dict() and book.active("inspire").note == "half"
    assert book.versions("inspire") == [1] and book.active_version("inspire") == 1
    # the same arrays again are the same file (content-addressed, the .npz bytes depend on the arrays alone)
    again = _calibration(0.5, "same arrays, another note")
    book.save(again)
    with session_scope(book.engine, readonly=True) as s:
        shas = {r.payload["arrays"]["sha256"] for r in s.scalars(sa.select(Row))}
    assert len(shas) == 1
    # the snapshot for processes without a database is written from the rows, marked as such
    snap = book.snapshot
    assert (snap / ADOPTED_MARK).is_file() and files.active_version("inspire", snap) == 1
    assert files.load_calibration("inspire", 2, snap).to_dict() == again.to_dict()
    book.activate("inspire", 0)
    assert book.active("inspire") is None and files.active_version("inspire", snap) == 0


def test_legacy_files_and_inline_arrays_are_adopted_once_and_audited(book):
    legacy = book.snapshot
    files.save_calibration(_calibration(0.3, "cli v1"), legacy)  # what `ufg calibrate fit` wrote before
    files.save_calibration(_calibration(0.6, "cli v2"), legacy)
    files.activate_calibration("inspire", 2, legacy)
    before = (legacy / "inspire" / "v1.json").read_text()
    with session_scope(book.engine) as s:  # an older studio's row, arrays inline (migration 0005's form)
        q.register_hand(s, "toyhand", joint_names=["j0"])
        q.add_calibration(s, "toyhand", _calibration(0.9, "inline").to_dict() | {"hand": "toyhand"}, version=1)
    assert adopt_legacy_files(book) == {"inspire": [1, 2]}
    assert book.active_version("inspire") == 2 and book.load("inspire", 1).note == "cli v1"
    assert (legacy / ADOPTED_MARK).is_file()
    assert _actions(book, "calibration.import") == [{"hand": "inspire", "versions": [1, 2]}]
    assert _actions(book, "calibration.arrays_moved") == [{"hand": "toyhand", "versions": [1]}]
    with session_scope(book.engine, readonly=True) as s:
        assert all("arrays" in r.payload for r in s.scalars(sa.select(Row)))
    assert book.load("toyhand", 1).blocks["index"].W[0, 0] == pytest.approx(load_hand("inspire").mapping[
        "index"].W[0][0] * 0.9)  # fmt: skip
    assert json.loads((legacy / "inspire" / "v1.json").read_text()) == json.loads(before)  # rewritten, same content
    # once: a file dropped in the folder later is not read, and a second adoption changes nothing
    book.activate("inspire", 1)
    late = _calibration(0.1, "late")
    late.version = 3
    files.write_calibration(late, legacy)
    assert adopt_legacy_files(book) == {}
    assert book.versions("inspire") == [1, 2] and book.active_version("inspire") == 1
    assert len(_actions(book, "calibration.import")) == 1 and len(_actions(book, "calibration.arrays_moved")) == 1


def test_the_book_is_the_retargeters_calibration_source(book, ufg_env):
    desc = load_hand("inspire")
    book.save(_calibration(0.5, "live"), activate=True)
    assert Retargeter.for_hand(desc).calibration_version == 0  # no source: the files (none under this data dir)
    install(book)
    try:
        assert calibration_source() is book
        rt = Retargeter.for_hand(desc)
        assert rt.calibration_version == 1 and rt.calibration.note == "live"
        assert Retargeter.for_hand(load_hand("inspire_left")).calibration_version == 1  # the mirror shares it
        book.activate("inspire", 0)
        assert Retargeter.for_hand(desc).calibration_version == 0
    finally:
        uninstall(book)
    assert calibration_source() is None
