"""PostgreSQL bulk path of :func:`annotation_db.queries.add_grasps`: a binary ``COPY grasps FROM STDIN``.

Part of :mod:`annotation_db.queries` (import from there).
"""

from __future__ import annotations

from typing import Any, cast

import sqlalchemy as sa
from sqlalchemy.orm import Session

from annotation_db.models import (
    Grasp,
)


class _GraspCopy:
    """Write validated ``grasps`` rows with a binary ``COPY grasps (...) FROM STDIN`` in the session's transaction.

    Values pass through the columns' own SQLAlchemy bind processors (UTC timestamps; JSON through the engine's
    serializer), so the stored bytes equal an INSERT's; the binary wire types are the table's column types read
    from the catalog (a length, CHECK, foreign key or unique violation fails the COPY as it fails an INSERT). A
    psycopg error is raised as the ``sqlalchemy.exc.DBAPIError`` subclass an INSERT gives (``IntegrityError``, ...).
    """

    def __init__(self, session: Session) -> None:
        import psycopg
        from psycopg import sql

        session.flush()  # rows the session still holds (an object added just before) go in first
        self._session = session
        self._error = psycopg.Error
        conn = session.connection()
        table = cast(sa.Table, Grasp.__table__)
        columns = [c for c in table.columns if c.name != "id"]
        self._keys = [c.name for c in columns]
        # LargeBinary's processor only wraps bytes in psycopg.Binary, which COPY's bytea type does not need
        self._processors = [
            None if isinstance(c.type, sa.LargeBinary) else c.type._cached_bind_processor(conn.dialect)
            for c in columns
        ]
        with conn.connection.driver_connection.cursor() as cur:  # type: ignore[union-attr]  # sqlalchemy: checked out, never None
            oids = dict(
                cur.execute(
                    "SELECT attname, atttypid::int FROM pg_attribute "
                    "WHERE attrelid = %s::regclass AND attnum > 0 AND NOT attisdropped",
                    (table.name,),
                ).fetchall()
            )
            self._statement = (
                sql.SQL("COPY {} ({}) FROM STDIN (FORMAT BINARY)")
                .format(sql.Identifier(table.name), sql.SQL(", ").join(map(sql.Identifier, self._keys)))
                .as_string(cur)
            )
        self._oids = [oids[k] for k in self._keys]

    def write(self, rows: list[dict[str, Any]]) -> None:
        procs = list(zip(self._keys, self._processors))
        values = [[p(row[k]) if p else row[k] for k, p in procs] for row in rows]
        raw = self._session.connection().connection.driver_connection
        try:
            with raw.cursor() as cur, cur.copy(self._statement) as copy:  # type: ignore[union-attr]  # as above
                copy.set_types(self._oids)
                for row in values:
                    copy.write_row(row)
        except self._error as exc:
            raise sa.exc.DBAPIError.instance(self._statement, None, exc, self._error) from exc
