"""Calibrations live in the database: copy every calibration file into ``calibrations`` rows.

Before this revision a calibration (JAM's W blocks + b, RTJ's J) was a file ``<store>/<hand>/v<N>.json`` and, when
made through the API, also a row; ``ufg calibrate`` made files only, and the hand's active one was the file
``active.json``. From here on the rows are the calibrations (``annotation_db.queries.calibrations``) and the files
their export form and the live path's cache. This revision adds no column: for every hand the database holds, each
file version it lacks becomes a row under the same version (``payload``: the file's JSON, ``sample_count`` and
``residual`` from it, an audit entry ``calibration.import``), and the version ``active.json`` names (what the live
path used; 0: none) becomes the hand's active row. Files stay where they are (the cache); a hand the database does not hold yet keeps its files
until the calibration routes first register it (``queries.import_calibration_files``).

The store is ``config.attributes["calibration_store"]`` (``annotation_db.migrate.upgrade(engine,
calibration_store=...)``), else the settings' ``<data>/calibrations``. Downgrading keeps the rows (the files were
never removed), so it changes nothing.

Revision ID: 0005
Revises: 0004
Create Date: 2026-12-25
"""

from __future__ import annotations

import datetime as dt
import logging
from pathlib import Path

import sqlalchemy as sa
from alembic import context, op

from server.core.config import get_settings

revision = "0005"
down_revision = "0004"
branch_labels = None
depends_on = None

log = logging.getLogger("alembic.runtime.migration")

# The tables as this revision knows them (not the models, which may change after it).
hands = sa.table("hands", sa.column("id", sa.Integer), sa.column("name", sa.String))
calibrations = sa.table(
    "calibrations",
    sa.column("id", sa.Integer),
    sa.column("hand_id", sa.Integer),
    sa.column("version", sa.Integer),
    sa.column("payload", sa.JSON),
    sa.column("sample_count", sa.Integer),
    sa.column("residual", sa.Float),
    sa.column("author_id", sa.Integer),
    sa.column("active", sa.Boolean),
    sa.column("created_at", sa.DateTime),
)
audit_log = sa.table(
    "audit_log",
    sa.column("actor_id", sa.Integer),
    sa.column("action", sa.String),
    sa.column("target_type", sa.String),
    sa.column("target_id", sa.String),
    sa.column("detail", sa.JSON),
    sa.column("created_at", sa.DateTime),
)


def _store() -> Path:
    store = context.config.attributes.get("calibration_store")
    if store is not None:
        return Path(store)

    return get_settings().calibration_store


def _naive_utc(text: str) -> dt.datetime:
    """A file's ``created_at`` (ISO 8601) as the naive UTC the timestamp columns hold; now when it has none."""
    try:
        when = dt.datetime.fromisoformat(text)
    except (TypeError, ValueError):
        when = dt.datetime.now(dt.UTC)
    when = when if when.tzinfo else when.replace(tzinfo=dt.UTC)
    return when.astimezone(dt.UTC).replace(tzinfo=None)


def upgrade() -> None:
    conn = op.get_bind()
    held_hands = dict(conn.execute(sa.select(hands.c.name, hands.c.id)).all())
    store = _store() if held_hands else None  # a new database holds no hand: nothing to copy, no settings read
    if store is None or not store.is_dir():
        return
    from server.retarget.calibration import chosen_version, list_calibrations, load_calibration

    for folder in sorted(p for p in store.iterdir() if p.is_dir()):
        versions = list_calibrations(folder.name, store)
        if not versions:
            continue
        hand_id = held_hands.get(folder.name)
        if hand_id is None:
            log.info("calibrations of %s stay files until the hand is registered", folder.name)
            continue
        held = set(conn.scalars(sa.select(calibrations.c.version).where(calibrations.c.hand_id == hand_id)))
        added = []
        for version in versions:
            if version in held:
                continue
            cal = load_calibration(folder.name, version, store)
            conn.execute(calibrations.insert().values(
                hand_id=hand_id, version=version, payload=cal.to_dict(), sample_count=int(cal.sample_count),
                residual=cal.joint_rms, author_id=None, active=False, created_at=_naive_utc(cal.created_at),
            ))  # fmt: skip
            added.append(version)
        now = dt.datetime.now(dt.UTC).replace(tzinfo=None)
        if added:
            conn.execute(audit_log.insert().values(
                actor_id=None, action="calibration.import", target_type="hand", target_id=str(hand_id),
                detail={"hand": folder.name, "versions": added, "migration": revision}, created_at=now,
            ))  # fmt: skip
        active = chosen_version(folder.name, store)  # what the live path used; None: active.json never written
        if active is not None:
            mine = calibrations.c.hand_id == hand_id
            conn.execute(calibrations.update().where(mine, calibrations.c.version != active).values(active=False))
            conn.execute(calibrations.update().where(mine, calibrations.c.version == active).values(active=True))
        log.info("calibrations of %s: %d file version(s) copied in, active %s", folder.name, len(added), active)


def downgrade() -> None:
    """The rows stay: the files they came from were kept, so the older code finds what it read before."""
