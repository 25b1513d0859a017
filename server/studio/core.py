"""Start-up wiring: the database (migrated or refused), the bundled hands and objects registered, the first admin.

``prepare_database(settings)`` opens the engine. The embedded default SQLite (no ``UFG_DATABASE_URL``) is migrated on
start (a fresh studio needs no extra step); any other database must already be at the newest migration
(``ufg db upgrade``), else start-up fails with that instruction. ``bootstrap(engine, settings)`` registers every hand
and object the studio can load (bundled and imported) that the database does not know yet, ends the sessions a
previous run left open and creates user ``admin`` when there is no user at all; it returns what it did.
"""

from __future__ import annotations

import datetime as dt
from dataclasses import dataclass, field
from pathlib import Path

import sqlalchemy as sa
from sqlalchemy.engine import Engine
from sqlalchemy.orm import Session

from annotation_db import queries
from annotation_db.backup import sqlite_copy
from annotation_db.engine import DatabaseError, check_migrated, make_engine, session_scope
from annotation_db.filestore import FileStore
from annotation_db.models import AnnotationSession, GraspObject, Hand, User, utcnow
from server.core.config import ASSETS_DIR, Settings


@dataclass
class StartupReport:
    """What start-up did: ``migrated_to`` (a revision, when it migrated), hands/objects registered, the first admin's
    token (shown once)."""

    revision: str = ""
    migrated_to: str | None = None
    backed_up_to: str | None = None  # the embedded database's copy taken before migrating it
    hands: list[str] = field(default_factory=list)
    objects: list[str] = field(default_factory=list)
    admin_token: str | None = None
    ended_sessions: int = 0
    warnings: list[str] = field(default_factory=list)


def uses_embedded_db(settings: Settings) -> bool:
    return not settings.database_url


def prepare_database(settings: Settings, report: StartupReport | None = None) -> Engine:
    """The engine for ``settings.db_url``, migrated (embedded SQLite) or checked (anything else)."""
    report = report if report is not None else StartupReport()
    engine = make_engine(settings.db_url)
    try:
        report.revision = check_migrated(engine)
    except DatabaseError as exc:
        if exc.code != "not_migrated" or not uses_embedded_db(settings):
            engine.dispose()
            raise
        from annotation_db.migrate import current_revision, upgrade

        older = current_revision(engine)
        if older is not None:  # a studio's data from an earlier ufg: keep a copy of it as it was
            report.backed_up_to = str(_copy_before_migrating(engine, settings, older))
        report.revision = report.migrated_to = upgrade(engine) or ""
    return engine


def _copy_before_migrating(engine: Engine, settings: Settings, revision: str) -> Path:
    """``<data>/before-upgrade/ufg-<revision>-<UTC time>.sqlite3``: the embedded database as it was, before ``ufg
    serve`` migrates it (restore it with ``ufg db restore`` after a full ``ufg db backup``, or copy it back)."""


    folder = settings.resolved_data_dir / "before-upgrade"
    folder.mkdir(parents=True, exist_ok=True)
    stamp = dt.datetime.now(dt.UTC).strftime("%Y%m%dT%H%M%SZ")
    target = folder / f"ufg-{revision}-{stamp}.sqlite3"
    if engine.url.database is None:
        raise RuntimeError(f"{engine.url!r}: an embedded database without a file")
    sqlite_copy(Path(engine.url.database), target)
    return target


def ensure_hand(session: Session, name: str, store: FileStore | None = None) -> Hand:
    """The database row of hand ``name``, registered from its description when missing (bundled hands with their
    files from ``assets/hands``; imported and mirrored ones from their description)."""
    hand = session.scalar(sa.select(Hand).where(Hand.name == name))
    if hand is not None:
        return hand

    folder = ASSETS_DIR / "hands" / name
    if (folder / "hand.toml").is_file():
        return queries.register_hand_folder(session, folder, store=store)
    from server.robots import load_hand

    desc = load_hand(name)
    return queries.register_hand(
        session,
        desc.name,
        joint_names=desc.joint_names,
        actuator_names=desc.actuator_names,
        version=int(desc.version),
        handedness=desc.handedness,
        description=desc.to_dict(),
    )


def ensure_object(session: Session, name: str, store: FileStore | None = None) -> GraspObject:
    """The database row of object ``name``, registered (category, scale, visual mesh) when missing."""
    obj = session.scalar(sa.select(GraspObject).where(GraspObject.name == name))
    if obj is not None:
        return obj
    from server.objects import load_object

    desc = load_object(name)
    mesh = desc.visual_mesh if store is not None and desc.visual_mesh and desc.visual_mesh.is_file() else None
    return queries.register_object(
        session,
        desc.name,
        desc.category,
        scale=float(desc.scale),
        mesh=mesh,
        mesh_name=mesh.name if mesh else None,
        store=store if mesh else None,
        meta={"mass": float(desc.mass), "radius": float(desc.radius)},
    )


def bootstrap(engine: Engine, settings: Settings, report: StartupReport | None = None) -> StartupReport:
    """Register the loadable hands and objects the database lacks, end the sessions a previous run left open (live
    sessions live in one server process's memory: run one studio process per database), create ``admin`` when there
    is no user."""
    from server.objects import list_objects
    from server.robots import list_hands

    report = report if report is not None else StartupReport()
    store = FileStore(settings.file_store)
    with session_scope(engine) as s:
        known_hands = set(s.scalars(sa.select(Hand.name)))
        known_objects = set(s.scalars(sa.select(GraspObject.name)))
    for name in list_hands():
        if name in known_hands:
            continue
        try:
            with session_scope(engine) as s:
                ensure_hand(s, name, store)
            report.hands.append(name)
        except Exception as exc:  # noqa: BLE001 (one broken stored hand must not stop the studio)
            report.warnings.append(f"hand {name!r} not registered: {exc}")
    for name in list_objects():
        if name in known_objects:
            continue
        try:
            with session_scope(engine) as s:
                ensure_object(s, name, store)
            report.objects.append(name)
        except Exception as exc:  # noqa: BLE001
            report.warnings.append(f"object {name!r} not registered: {exc}")
    with session_scope(engine) as s:
        # live sessions are in memory: the ones a previous run left open cannot be resumed
        report.ended_sessions = s.execute(  # type: ignore[attr-defined]  # sqlalchemy: an UPDATE gives a CursorResult
            sa.update(AnnotationSession).where(AnnotationSession.ended_at.is_(None)).values(ended_at=utcnow())
        ).rowcount
        if s.scalar(sa.select(sa.func.count(User.id))) == 0:
            _, report.admin_token = queries.create_user(s, "admin", "admin")
    return report
