"""Engines and transactions.

``make_engine(url)``: SQLite (default ``sqlite:///<data>/ufg.sqlite3``) in WAL mode with foreign keys on and a busy
timeout, so several threads or processes can write without "database is locked"; PostgreSQL with
``postgresql+psycopg://user@host:port/db``. ``session_scope(engine)`` is one transaction: committed on success,
rolled back on any exception, so nothing is ever half-written. ``check_migrated(engine)`` is what the server calls on
start.
"""

from __future__ import annotations

import contextlib
import functools
import json
from collections.abc import Iterator
from pathlib import Path

import sqlalchemy as sa
from sqlalchemy.engine import Engine
from sqlalchemy.orm import Session, sessionmaker
from sqlalchemy.pool import StaticPool

from server.core.config import get_settings
from server.errors import UserError

SQLITE_BUSY_TIMEOUT_MS = 30_000
READONLY_OPTION = "ufg_readonly"


class DatabaseError(UserError):
    """The database cannot be used as asked (bad URL, not migrated, unreachable)."""

    code = "database"


_NAME_LIST_TEXT: dict[tuple, str] = {}


_SCALARS = (str, int, float, bool, type(None))


@functools.lru_cache(maxsize=4096)
def _loads_names(text: str) -> tuple[str, ...] | None:
    value = json.loads(text)
    if type(value) is list and all(type(v) is str for v in value):
        return tuple(value)
    return None


@functools.lru_cache(maxsize=4096)
def _loads_flat(text: str) -> tuple[tuple[str, object], ...] | None:
    value = json.loads(text)
    if type(value) is dict and all(type(v) in _SCALARS for v in value.values()):
        return tuple(value.items())
    return None


def json_dumps(value) -> str:
    """JSON for the JSON columns. Name lists (joint names, ...) repeat on every grasp row: their text is cached.

    A cached key only ever holds strings, and a string equals nothing but a string, so a hit is always exact.
    """
    if type(value) is list and len(value) <= 256:
        key = tuple(value)
        try:
            return _NAME_LIST_TEXT[key]
        except KeyError:
            pass
        except TypeError:  # unhashable elements
            return json.dumps(value)
        text = json.dumps(value)
        if len(_NAME_LIST_TEXT) < 4096 and all(type(v) is str for v in value):
            _NAME_LIST_TEXT[key] = text
        return text
    return json.dumps(value)


def json_loads(text: str | bytes):
    """Inverse of :func:`json_dumps`; repeated name lists are parsed once (a fresh list is returned each time)."""
    if isinstance(text, (bytes, bytearray, memoryview)):
        text = bytes(text).decode("utf-8")
    if len(text) <= 8192 and text.startswith('["'):
        names = _loads_names(text)
        if names is not None:
            return list(names)
    elif len(text) <= 512 and text.startswith("{"):  # small flat objects (quality/lift parameters) repeat too
        items = _loads_flat(text)
        if items is not None:
            return dict(items)
    return json.loads(text)


def default_url() -> str:
    return get_settings().db_url


def make_engine(url: str | None = None, echo: bool = False, **kwargs) -> Engine:
    """An engine for ``url`` (default: the settings' ``db_url``).

    SQLite: the parent folder is created; every connection runs ``PRAGMA journal_mode=WAL``, ``foreign_keys=ON``,
    ``busy_timeout``, ``synchronous=NORMAL``; transactions start with ``BEGIN IMMEDIATE`` for writers so two writers
    queue instead of failing. PostgreSQL: ``pool_pre_ping`` on.
    """
    url = url or default_url()
    try:
        parsed = sa.engine.make_url(url)
    except sa.exc.ArgumentError as exc:
        raise DatabaseError(f"bad database URL {url!r}: {exc}") from None
    backend = parsed.get_backend_name()
    if backend == "sqlite":
        return _sqlite_engine(parsed, echo=echo, **kwargs)
    if backend == "postgresql":
        if parsed.get_driver_name() not in ("psycopg",):
            raise DatabaseError(
                f"use the psycopg 3 driver: postgresql+psycopg://... (got {parsed.drivername})"
            )
        kwargs.setdefault("pool_pre_ping", True)
        return sa.create_engine(
            parsed, echo=echo, json_serializer=json_dumps, json_deserializer=json_loads, **kwargs
        )
    raise DatabaseError(f"unsupported database {backend!r}: use sqlite:///PATH or postgresql+psycopg://...")


def _sqlite_engine(parsed: sa.engine.URL, echo: bool, **kwargs) -> Engine:
    database = parsed.database
    if database and database != ":memory:" and not database.startswith("file:"):
        Path(database).expanduser().parent.mkdir(parents=True, exist_ok=True)
    else:
        kwargs.setdefault("poolclass", StaticPool)
    connect_args = dict(kwargs.pop("connect_args", {}))
    connect_args.setdefault("timeout", SQLITE_BUSY_TIMEOUT_MS / 1000)
    connect_args.setdefault("check_same_thread", False)
    engine = sa.create_engine(
        parsed,
        echo=echo,
        connect_args=connect_args,
        json_serializer=json_dumps,
        json_deserializer=json_loads,
        **kwargs,
    )

    @sa.event.listens_for(engine, "connect")
    def _on_connect(dbapi_conn, _record) -> None:
        # Take over transaction control from pysqlite so BEGIN IMMEDIATE below is the only BEGIN.
        dbapi_conn.isolation_level = None
        cur = dbapi_conn.cursor()
        cur.execute("PRAGMA journal_mode=WAL")
        cur.execute("PRAGMA foreign_keys=ON")
        cur.execute(f"PRAGMA busy_timeout={SQLITE_BUSY_TIMEOUT_MS}")
        cur.execute("PRAGMA synchronous=NORMAL")
        cur.close()

    @sa.event.listens_for(engine, "begin")
    def _on_begin(conn) -> None:
        # Writers take the write lock up front (BEGIN IMMEDIATE): two read-then-write transactions queue on the busy
        # timeout instead of one failing with SQLITE_BUSY on the lock upgrade. Read-only work (exports) uses a plain
        # deferred BEGIN so a long export never blocks annotators (WAL gives it a consistent snapshot).
        if conn.get_execution_options().get(READONLY_OPTION):
            conn.exec_driver_sql("BEGIN")
        else:
            conn.exec_driver_sql("BEGIN IMMEDIATE")

    return engine


_SESSIONMAKERS: dict[int, sessionmaker] = {}


def sessionmaker_for(engine: Engine) -> sessionmaker:
    maker = _SESSIONMAKERS.get(id(engine))
    if maker is None or maker.kw.get("bind") is not engine:
        maker = sessionmaker(bind=engine, expire_on_commit=False)
        _SESSIONMAKERS[id(engine)] = maker
    return maker


@contextlib.contextmanager
def read_connection(engine: Engine) -> Iterator[sa.Connection]:
    """A read-only connection in one transaction (a consistent snapshot), for streaming exports."""
    with engine.connect() as conn:
        conn = conn.execution_options(**{READONLY_OPTION: True})
        with conn.begin():
            if conn.dialect.name == "postgresql":
                # A consistent snapshot across the plan and the stream, and whole-result plans for the server-side
                # cursor (PostgreSQL otherwise plans cursors for the first 10 % of rows).
                conn.exec_driver_sql("SET TRANSACTION ISOLATION LEVEL REPEATABLE READ READ ONLY")
                conn.exec_driver_sql("SET LOCAL cursor_tuple_fraction = 1.0")
            yield conn


@contextlib.contextmanager
def session_scope(engine: Engine, readonly: bool = False) -> Iterator[Session]:
    """One transaction: commit when the block ends normally, roll back on any exception.

    ``readonly=True`` marks a transaction that only reads (on SQLite it does not take the write lock).
    """
    session = sessionmaker_for(engine)()
    try:
        if readonly:
            session.connection(execution_options={READONLY_OPTION: True})
        yield session
        session.commit()
    except BaseException:
        session.rollback()
        raise
    finally:
        session.close()


def is_sqlite(engine: Engine) -> bool:
    return engine.dialect.name == "sqlite"


def check_migrated(engine: Engine) -> str:
    """Raise :class:`DatabaseError` unless the database is at the newest migration; return that revision."""
    from annotation_db.migrate import current_revision, head_revision

    try:
        current = current_revision(engine)
    except sa.exc.OperationalError as exc:
        raise DatabaseError(f"cannot open the database {engine.url!r}: {exc.orig}") from None
    head = head_revision()
    if current is None:
        raise DatabaseError("database is not migrated: run `ufg db upgrade`", code="not_migrated")
    if current != head:
        raise DatabaseError(
            f"database is not migrated (at revision {current}, code expects {head}): run `ufg db upgrade`",
            code="not_migrated",
        )
    return current
