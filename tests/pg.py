"""A throwaway PostgreSQL server for the database tests, and the ``db_url`` fixture over both backends.

The server is Debian's PostgreSQL (``/usr/lib/postgresql/*/bin``; ``make test`` installs it), initialised in a fresh
temporary folder owned by the ``postgres`` user (initdb refuses to run as root), listening on 127.0.0.1 on a free
port with its socket in that folder. It is started once per test process, on first use, and stopped at exit.
Outside CI a machine without PostgreSQL skips the PostgreSQL half with the reason; in CI (``CI=true``) that fails.

Use in a test module::

    pytest_plugins = ("pg",)  # fixtures db_url (fresh empty database) and db_engine (migrated), both backends
"""

from __future__ import annotations

import atexit
import glob
import itertools
import os
import pwd
import shutil
import socket
import subprocess
import tempfile
import uuid
from pathlib import Path

import pytest
from conftest import in_ci

_SERVER: PgServer | None = None
_SERVER_ERROR: str | None = None
_COUNTER = itertools.count()


def _pg_bin() -> Path | None:
    found = sorted(glob.glob("/usr/lib/postgresql/*/bin/initdb"), key=lambda p: int(Path(p).parts[-3]))
    return Path(found[-1]).parent if found else None


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class PgServer:
    """One PostgreSQL cluster in a temporary folder; ``url(dbname)`` gives a SQLAlchemy URL."""

    def __init__(self) -> None:
        bindir = _pg_bin()
        if bindir is None:
            raise RuntimeError(
                "PostgreSQL is not installed (no /usr/lib/postgresql/*/bin/initdb; run `make test`)"
            )
        self.bindir = bindir
        self.root = Path(tempfile.mkdtemp(prefix="ufg-pg-"))
        self.data = self.root / "data"
        self.port = _free_port()
        self._as_postgres = os.geteuid() == 0
        if self._as_postgres:
            try:
                pw = pwd.getpwnam("postgres")
            except KeyError:
                raise RuntimeError(
                    "running as root but there is no `postgres` user to run PostgreSQL as"
                ) from None
            os.chown(self.root, pw.pw_uid, pw.pw_gid)
        self.user = "postgres" if self._as_postgres else pwd.getpwuid(os.geteuid()).pw_name
        _stop_orphans(self._run_as_postgres if self._as_postgres else None)
        (self.root / OWNER_FILE).write_text(str(os.getpid()))
        opts = (
            f"-c listen_addresses=127.0.0.1 -p {self.port} -k {self.root} -c fsync=off -c max_connections=60"
        )
        try:
            self._run(
                "initdb", "-D", str(self.data), "--auth=trust", "-U", self.user, "-E", "UTF8", "--no-sync"
            )
            self._run(
                "pg_ctl", "-D", str(self.data), "-o", opts, "-w", "-l", str(self.root / "log.txt"), "start"
            )
        except BaseException:
            shutil.rmtree(self.root, ignore_errors=True)
            raise
        atexit.register(self.stop)

    def _run_as_postgres(self, cmd: list[str]) -> list[str]:
        return ["runuser", "-u", "postgres", "--", *cmd]

    def _run(self, exe: str, *args: str) -> None:
        cmd = [str(self.bindir / exe), *args]
        if self._as_postgres:
            cmd = ["runuser", "-u", "postgres", "--", *cmd]
        proc = subprocess.run(cmd, check=False, capture_output=True, text=True, timeout=60)
        if proc.returncode != 0:
            raise RuntimeError(f"{exe} failed: {proc.stderr.strip() or proc.stdout.strip()}")

    def url(self, dbname: str = "postgres") -> str:
        return f"postgresql+psycopg://{self.user}@127.0.0.1:{self.port}/{dbname}"

    def create_database(self) -> str:
        import psycopg

        name = f"t{os.getpid()}_{next(_COUNTER)}_{uuid.uuid4().hex[:6]}"
        with psycopg.connect(
            f"host=127.0.0.1 port={self.port} user={self.user} dbname=postgres", autocommit=True
        ) as c:
            c.execute(f'CREATE DATABASE "{name}"')
        return self.url(name)

    def stop(self) -> None:
        if self.data.exists():
            try:
                self._run("pg_ctl", "-D", str(self.data), "-m", "immediate", "-w", "stop")
            except (RuntimeError, subprocess.TimeoutExpired):
                pass
        shutil.rmtree(self.root, ignore_errors=True)


OWNER_FILE = "owner.pid"


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _stop_orphans(wrap) -> None:
    """Stop clusters this helper started for test processes that have died (a killed pytest cannot run atexit)."""
    bindir = _pg_bin()
    for root in Path(tempfile.gettempdir()).glob("ufg-pg-*"):
        owner = root / OWNER_FILE
        try:
            pid = int(owner.read_text())
        except (OSError, ValueError):
            continue
        if _alive(pid):
            continue
        if (root / "data" / "postmaster.pid").exists() and bindir is not None:
            cmd = [str(bindir / "pg_ctl"), "-D", str(root / "data"), "-m", "immediate", "-w", "stop"]
            subprocess.run(wrap(cmd) if wrap else cmd, capture_output=True, check=False, timeout=60)
        shutil.rmtree(root, ignore_errors=True)


def pg_server() -> PgServer:
    """The process's PostgreSQL server (started on first call); skips (or fails in CI) when it cannot run."""
    global _SERVER, _SERVER_ERROR
    if _SERVER is None and _SERVER_ERROR is None:
        try:
            _SERVER = PgServer()
        except (RuntimeError, OSError, subprocess.TimeoutExpired) as exc:
            _SERVER_ERROR = str(exc)
    if _SERVER is None:
        reason = f"PostgreSQL unavailable: {_SERVER_ERROR}"
        if in_ci():
            pytest.fail(f"CI=true but {reason}", pytrace=False)
        pytest.skip(reason)
    return _SERVER


@pytest.fixture(params=["sqlite", "postgresql"])
def db_url(request, tmp_path) -> str:
    """A fresh, empty database URL: a real SQLite file, or a new database on the throwaway PostgreSQL server."""
    if request.param == "sqlite":
        return f"sqlite:///{tmp_path / 'ufg.sqlite3'}"
    return pg_server().create_database()


@pytest.fixture()
def db_engine(db_url):
    """A migrated engine on a fresh database of each backend (disposed afterwards)."""
    from annotation_db.engine import make_engine
    from annotation_db.migrate import upgrade

    engine = make_engine(db_url)
    upgrade(engine)
    yield engine
    engine.dispose()
