"""Backups of a studio: the annotation database and the data folder's stores, taken while the server runs.

A backup is one folder (``ufg db backup DEST``)::

    DEST/manifest.json      what is inside: counts, schema revision, the SHA-256 of every file
    DEST/ufg.sqlite3        SQLite: a consistent copy (SQLite's online backup API, one read snapshot)
    DEST/database.pgdump    PostgreSQL: ``pg_dump --format=custom`` of the same snapshot the counts were read in
    DEST/files/ hands/ objects/ calibrations/   the data folder's stores (``exports/`` with ``with_exports``)

Consistency: the database is copied first, in one snapshot, and the stores after it. Every blob a database row
names was written (atomically, ``annotation_db.filestore``) before its row was committed, so it is on disk when the
stores are copied; the backup then checks that every ``files`` row of the snapshot has its blob. Files written while
the backup runs may be copied too; they are harmless extras (no row of the snapshot names them). Temporary files
(names starting with ``.``) are never copied. The backup is written into ``.DEST.partial-*`` beside ``DEST`` and
renamed into place at the very end: a backup killed half-way never looks complete.

:func:`check_backup` re-hashes every file against the manifest (the file store's blobs also against their names);
:func:`restore` checks first, refuses a data folder or database that already holds data unless ``force`` (then the
old SQLite file and stores are moved aside into ``<data>/replaced-<time>/``, never deleted; PostgreSQL is restored
with ``pg_restore --clean``), and restores a backup only into the same kind of database it came from.

:func:`list_backups` / :func:`prune_backups` serve the server's periodic backups (``server.studio.backup_schedule``):
only folders named ``ufg-backup-*`` with a manifest are ever pruned.

Public: :func:`backup`, :func:`check_backup`, :func:`restore`, :func:`list_backups`, :func:`prune_backups`,
:func:`read_manifest`, :func:`read_manifest_summary`, :class:`BackupError`, :data:`STORES`.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import functools
import glob
import hashlib
import json
import os
import shutil
import sqlite3
import subprocess
import tempfile
from collections.abc import Callable, Iterator
from importlib.metadata import version
from pathlib import Path
from typing import Any

import msgspec
import sqlalchemy as sa
from sqlalchemy.engine import Engine

from annotation_db.datalock import hold
from annotation_db.engine import DatabaseError
from annotation_db.filestore import sha256_file
from server.errors import UserError

FORMAT = "ufg-backup"
VERSION = 1
MANIFEST = "manifest.json"
SQLITE_FILE = "ufg.sqlite3"
PG_FILE = "database.pgdump"
STORES = ("files", "hands", "objects", "calibrations")
"""Data-folder stores a backup carries. ``cache/`` (CoACD decompositions) is rebuilt on demand; ``exports/`` can be
written again from the database, and is carried only when asked."""

Progress = Callable[[int, int, str], None]
"""``progress(bytes_done, bytes_total, what)``."""

_CHUNK = 1 << 20


class BackupError(UserError):
    """A backup cannot be written, is incomplete or damaged, or cannot be restored where asked."""

    code = "backup"


# -- backup ---------------------------------------------------------------------------------------------------------


def backup(
    engine: Engine,
    data_dir: Path,
    dest: Path,
    with_exports: bool = False,
    progress: Progress | None = None,
    link_dest: Path | None = None,
) -> dict:
    """Back up ``engine``'s database (at any schema revision: back up before ``ufg db upgrade``) and ``data_dir``'s
    stores into the new folder ``dest`` (absent or empty). Returns the manifest (also in ``dest/manifest.json``).

    ``link_dest``: an earlier complete backup (on the same file system). File-store blobs it already holds, same
    name and size, are hard-linked from it instead of copied (blobs never change: their name is their SHA-256), so
    a daily backup costs only the new blobs. Linked copies share their bytes on disk: a blob damaged in one backup
    is damaged in all that link it (:func:`check_backup` finds it)."""
    dest = Path(dest).expanduser().resolve()
    data_dir = Path(data_dir).expanduser().resolve()
    if dest.exists() and (not dest.is_dir() or any(dest.iterdir())):
        raise BackupError(f"{dest} already exists and is not an empty folder: back up into a new folder")
    if is_inside(dest, data_dir):
        raise BackupError(f"{dest} is inside the data folder {data_dir}: back up somewhere else")
    revision = _backup_revision(engine)
    try:
        dest.parent.mkdir(parents=True, exist_ok=True)
        partial = Path(tempfile.mkdtemp(prefix=f".{dest.name}.partial-", dir=dest.parent))
    except OSError as exc:
        raise BackupError(f"cannot write a backup into {dest.parent}: {exc}") from None
    try:
        kind = engine.dialect.name
        if kind == "sqlite":
            db_file, counts, blobs = _sqlite_snapshot(engine, partial / SQLITE_FILE)
        elif kind == "postgresql":
            db_file, counts, blobs = _pg_snapshot(engine, partial / PG_FILE)
        else:  # pragma: no cover - make_engine accepts only these two
            raise BackupError(f"cannot back up a {kind} database")
        stores = [s for s in STORES if (data_dir / s).is_dir()]
        if with_exports and (data_dir / "exports").is_dir():
            stores.append("exports")
        sources = [(data_dir / s, Path(s)) for s in stores]
        total = sum(p.stat().st_size for root, _ in sources for p in _walk(root))
        done = [0]

        def copied(n: int, what: str) -> None:
            done[0] += n
            if progress is not None:
                progress(done[0], total, what)

        checksums: dict[str, str] = {db_file.name: sha256_file(db_file)}
        store_sizes: dict[str, dict[str, int]] = {}
        corrupt: list[str] = []
        linkable = _linkable_blobs(link_dest)
        for root, rel in sources:
            n_files = n_bytes = n_linked = 0
            for path in _walk(root):
                name = (rel / path.relative_to(root)).as_posix()
                size = path.stat().st_size
                if name in linkable and _link(linkable[name], partial / name, size):
                    sha = path.name
                    n_linked += 1
                    copied(size, name)
                else:
                    sha, size = _copy_hashed(path, partial / name, functools.partial(copied, what=name))
                if rel.as_posix() == "files" and path.name != sha:
                    corrupt.append(name)
                checksums[name] = sha
                n_files += 1
                n_bytes += size
            store_sizes[rel.as_posix()] = {"files": n_files, "bytes": n_bytes}
            if n_linked:
                store_sizes[rel.as_posix()]["linked"] = n_linked
        if corrupt:
            raise BackupError(
                f"{len(corrupt)} blobs of the file store no longer match their SHA-256 ({', '.join(corrupt[:3])}): "
                "the backup would carry the damage; see `ufg db check-files`",
                code="checksum",
            )
        missing = sorted(b for b in blobs if f"files/{b[:2]}/{b}" not in checksums)
        if missing:
            raise BackupError(
                f"{len(missing)} files the database names are not in the file store {data_dir / 'files'} "
                f"({', '.join(missing[:3])}): see `ufg db check-files`",
                code="missing_files",
            )
        manifest = {
            "format": FORMAT,
            "version": VERSION,
            "created_at": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
            "ufg_version": _ufg_version(),
            "database": {"kind": kind, "file": db_file.name, "revision": revision},
            "counts": counts,
            "stores": store_sizes,
            "sha256": checksums,
        }
        if linkable:
            manifest["linked_from"] = Path(link_dest).name  # type: ignore[arg-type]
        _write_json(partial / MANIFEST, manifest)
        if dest.exists():
            dest.rmdir()  # empty (checked above)
        os.replace(partial, dest)
    except BaseException as exc:
        shutil.rmtree(partial, ignore_errors=True)
        if isinstance(
            exc, (OSError, sqlite3.Error)
        ):  # a full disk, a file removed while copying, a locked database
            raise BackupError(
                f"the backup stopped and nothing of it was kept: {exc} (if a file changed while it ran, run it again)",
                code="backup_failed",
            ) from exc
        raise
    return manifest


def _backup_revision(engine: Engine) -> str:
    """The schema revision of the database to back up: any migrated one (a backup *before* `ufg db upgrade` is the
    point), not an empty or unreachable database."""
    from annotation_db.migrate import current_revision

    try:
        revision = current_revision(engine)
    except sa.exc.OperationalError as exc:
        raise DatabaseError(f"cannot open the database {engine.url!r}: {exc.orig}") from None
    if revision is None:
        raise BackupError(
            "the database is empty (no schema revision): nothing to back up", code="not_migrated"
        )
    return revision


def _linkable_blobs(link_dest: Path | None) -> dict[str, Path]:
    """The file-store blobs of the complete backup ``link_dest`` whose manifest hash is their name, by path."""
    if link_dest is None:
        return {}
    prev = Path(link_dest).expanduser().resolve()
    listed = read_manifest(prev)["sha256"]
    return {
        name: prev / name
        for name, sha in listed.items()
        if name.startswith("files/") and Path(name).name == sha
    }


def _link(src: Path, dst: Path, size: int) -> bool:
    """Hard-link ``src`` (an earlier backup's blob) at ``dst`` when it is there with ``size`` bytes; False (copy
    instead) when it is not, or the file system refuses (another device, no hard links)."""
    try:
        if src.stat().st_size != size:
            return False
        dst.parent.mkdir(parents=True, exist_ok=True)
        os.link(src, dst)
        return True
    except OSError:
        return False


def _sqlite_snapshot(engine: Engine, target: Path) -> tuple[Path, dict, set[str]]:
    """Copy the SQLite database to ``target`` in one read snapshot (the online backup API, all pages in one step);
    the counts and blob list are read from the copy, so they describe exactly what it holds."""
    source = engine.url.database
    if not source or source == ":memory:" or not Path(source).is_file():
        raise BackupError(f"no SQLite file to back up at {source!r}")
    sqlite_copy(Path(source).resolve(), target)
    copy = sa.create_engine(f"sqlite:///{target}")
    try:
        with copy.connect() as conn:
            counts, blobs = _counts(conn)
    finally:
        copy.dispose()
    return target, counts, blobs


def sqlite_copy(source: Path, target: Path) -> None:
    """Copy the SQLite database ``source`` to the new file ``target`` in one read snapshot (the online backup API,
    all pages in one step: writers go on, no commit is half-seen), as one self-contained file, and check it with
    ``PRAGMA integrity_check``."""
    # opened read-write but only read: a read-only open of a WAL database fails without its -shm file
    src = sqlite3.connect(Path(source), timeout=30)
    dst = sqlite3.connect(target)
    try:
        src.backup(dst)
        dst.execute("PRAGMA journal_mode=DELETE")  # the copy is one self-contained file
        problems = [row[0] for row in dst.execute("PRAGMA integrity_check")]
        if problems != ["ok"]:
            raise BackupError(f"the database copy fails SQLite's integrity check: {'; '.join(problems[:3])}")
    finally:
        dst.close()
        src.close()


def _pg_snapshot(engine: Engine, target: Path) -> tuple[Path, dict, set[str]]:
    """``pg_dump`` of the snapshot the counts are read in: a repeatable-read transaction exports its snapshot,
    ``pg_dump --snapshot`` dumps exactly that (PostgreSQL's own way to share one view of the data)."""
    pg_dump = _pg_tool("pg_dump")
    with engine.connect().execution_options(isolation_level="REPEATABLE READ") as conn, conn.begin():
        snapshot = conn.execute(sa.text("SELECT pg_export_snapshot()")).scalar_one()
        counts, blobs = _counts(conn)
        _run_pg(
            [pg_dump, "--format=custom", "--no-owner", "--no-privileges", f"--snapshot={snapshot}",
             "--file", str(target), "--dbname", _libpq_uri(engine.url)],
            engine.url,
            "pg_dump",
        )  # fmt: skip
    return target, counts, blobs


def _counts(conn: sa.Connection) -> tuple[dict, set[str]]:
    """What a manifest says about a database: grasps by status, users, hands, objects; and every blob it names."""
    grasps = {
        str(s): int(n)
        for s, n in conn.execute(sa.text("SELECT status, count(*) FROM grasps GROUP BY status"))
    }
    counts = {"grasps": grasps, "grasps_total": sum(grasps.values())}
    for table in ("users", "hands", "objects", "calibrations", "files"):
        counts[table] = int(conn.execute(sa.text(f"SELECT count(*) FROM {table}")).scalar_one())
    blobs = {str(s) for (s,) in conn.execute(sa.text("SELECT sha256 FROM files"))}
    return counts, blobs


# -- check ----------------------------------------------------------------------------------------------------------


def check_backup(src: Path, progress: Progress | None = None) -> dict:
    """The manifest of the backup at ``src`` after re-hashing every file it lists; :class:`BackupError` naming what
    is missing, damaged or extra."""
    src = Path(src).expanduser().resolve()
    manifest = read_manifest(src)
    listed: dict[str, str] = manifest["sha256"]
    total = sum((src / name).stat().st_size for name in listed if (src / name).is_file())
    done = 0
    missing, damaged = [], []
    for name, sha in listed.items():
        path = src / name
        if not path.is_file():
            missing.append(name)
            continue
        actual = sha256_file(path)
        done += path.stat().st_size
        if progress is not None:
            progress(done, total, name)
        if actual != sha or (name.startswith("files/") and path.name != sha):
            damaged.append(name)
    present = {p.relative_to(src).as_posix() for p in _walk(src)} - {MANIFEST}
    extra = sorted(present - set(listed))
    problems = []
    if missing:
        problems.append(f"{len(missing)} files missing ({', '.join(missing[:3])})")
    if damaged:
        problems.append(f"{len(damaged)} files damaged: their SHA-256 changed ({', '.join(damaged[:3])})")
    if extra:
        problems.append(f"{len(extra)} files not in the manifest ({', '.join(extra[:3])})")
    if problems:
        raise BackupError(f"the backup at {src} is not intact: {'; '.join(problems)}", code="damaged")
    return manifest


def read_manifest(src: Path) -> dict:
    """``src/manifest.json``, checked to be a backup manifest this version understands."""
    path = _manifest_path(src)
    try:
        manifest = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise BackupError(f"{path} is not readable JSON: {exc}", code="damaged") from None
    if not isinstance(manifest, dict):
        raise BackupError(f"{path} is not a UFG Studio backup manifest", code="damaged")
    _check_manifest(path, manifest, isinstance(manifest.get("sha256"), dict))
    for name in manifest["sha256"]:
        if not isinstance(name, str) or name.startswith("/") or ".." in Path(name).parts:
            raise BackupError(f"{path} names a file outside the backup: {name!r}", code="damaged")
    return manifest


class _ManifestHead(msgspec.Struct):
    """A manifest's fields but its file list: ``sha256`` (an entry per file, megabytes for a big store) is kept
    as raw JSON, not decoded; fields a manifest does not have are None."""

    format: Any = None
    version: Any = None
    created_at: Any = None
    ufg_version: Any = None
    database: Any = None
    counts: Any = None
    stores: Any = None
    linked_from: Any = None
    sha256: msgspec.Raw = msgspec.Raw()


def read_manifest_summary(src: Path) -> dict:
    """``src/manifest.json`` without its file list (``sha256``, checked to be a JSON object, not read): what a
    listing of backups needs, with the format and version checks of :func:`read_manifest`. Measured on a manifest
    of 100k files (15 MB): 0.01 s against 0.9 s for :func:`read_manifest`, which the server's listing and pruning
    ran on every kept backup."""
    path = _manifest_path(src)
    try:
        head = msgspec.json.decode(path.read_bytes(), type=_ManifestHead)
    except (OSError, msgspec.DecodeError) as exc:
        raise BackupError(f"{path} is not readable JSON: {exc}", code="damaged") from None
    fields = (f for f in head.__struct_fields__ if f != "sha256")
    summary = {f: getattr(head, f) for f in fields if getattr(head, f) is not None}
    _check_manifest(path, summary, bytes(memoryview(head.sha256)[:1]) == b"{")
    return summary


def _manifest_path(src: Path) -> Path:
    path = Path(src) / MANIFEST
    if not path.is_file():
        raise BackupError(
            f"{src} is not a UFG Studio backup (no {MANIFEST}): give the folder `ufg db backup` wrote"
        )
    return path


def _check_manifest(path: Path, manifest: dict, has_file_list: bool) -> None:
    """The checks every reader of a manifest makes: our format, this version, a database entry and a file list."""
    if manifest.get("format") != FORMAT:
        raise BackupError(f"{path} is not a UFG Studio backup manifest", code="damaged")
    if manifest.get("version") != VERSION:
        raise BackupError(
            f"{path} is backup format version {manifest.get('version')!r}; this ufg reads version {VERSION}"
        )
    if not has_file_list or not isinstance(manifest.get("database"), dict):
        raise BackupError(f"{path} lacks its file list or database entry", code="damaged")


# -- a folder of backups --------------------------------------------------------------------------------------------

SCHEDULED_PREFIX = "ufg-backup-"
"""Name prefix of the backups the server takes on its own (the only ones :func:`prune_backups` removes)."""


def list_backups(folder: Path) -> list[tuple[Path, dict]]:
    """The complete backups directly in ``folder`` (a readable manifest), oldest first by their ``created_at``, each
    with its manifest's summary (:func:`read_manifest_summary`: all but the file list)."""
    found = []
    folder = Path(folder)
    if not folder.is_dir():
        return []
    for path in folder.iterdir():
        if path.is_dir() and not path.name.startswith("."):
            with contextlib.suppress(BackupError):
                found.append((path, read_manifest_summary(path)))
    return sorted(found, key=lambda item: (item[1].get("created_at", ""), item[0].name))


def prune_backups(folder: Path, keep: int) -> list[Path]:
    """Remove the oldest complete ``ufg-backup-*`` backups in ``folder`` beyond the newest ``keep``, and partial
    ones a killed server left (``.ufg-backup-*.partial-*``); returns what it removed. Call it between backups."""
    if keep < 1:
        raise BackupError(f"keep at least one backup, got {keep}")
    ours = [path for path, _ in list_backups(folder) if path.name.startswith(SCHEDULED_PREFIX)]
    removed = ours[:-keep]
    for path in removed:
        shutil.rmtree(path)
    # what a killed server left half-written (a running backup removes its own on any error)
    for stale in Path(folder).glob(f".{SCHEDULED_PREFIX}*.partial-*"):
        shutil.rmtree(stale, ignore_errors=True)
        removed.append(stale)
    return removed


# -- restore --------------------------------------------------------------------------------------------------------


def restore(
    src: Path, engine: Engine, data_dir: Path, force: bool = False, progress: Progress | None = None
) -> dict:
    """Restore the backup at ``src`` into ``engine``'s database and ``data_dir``'s stores; returns its manifest.

    Checked first (:func:`check_backup`): a damaged backup restores nothing. The target must hold no data (no
    tables in the database, empty stores) unless ``force``: then the old SQLite file and stores move into
    ``data_dir/replaced-<UTC time>/`` (PostgreSQL: ``pg_restore --clean`` replaces the tables). Refused while a
    server runs on ``data_dir`` (``annotation_db.datalock``): it would go on writing into the files moved aside."""

    src = Path(src).expanduser().resolve()
    data_dir = Path(data_dir).expanduser().resolve()
    with hold(data_dir, exclusive=True, what="restore"):
        try:
            return _restore(src, engine, data_dir, force, progress)
        except (OSError, sqlite3.Error) as exc:
            raise BackupError(
                f"the restore stopped: {exc}. What it replaced is in {data_dir}/replaced-*/ (nothing was deleted); "
                "free what is missing (space, permissions) and restore again with --force",
                code="restore_failed",
            ) from exc


def _restore(src: Path, engine: Engine, data_dir: Path, force: bool, progress: Progress | None) -> dict:
    manifest = check_backup(src, progress)
    kind = manifest["database"]["kind"]
    if engine.dialect.name != kind:
        raise BackupError(
            f"the backup holds a {kind} database and the target is {engine.dialect.name}: restore into the same "
            "kind (--db URL), then move data between databases with `ufg export` / the API"
        )
    occupied = _occupied(engine, data_dir)
    if occupied and not force:
        raise BackupError(
            f"the target already holds data ({'; '.join(occupied)}): restore into an empty data folder and "
            "database, or pass --force to move the present data aside (nothing is deleted)",
            code="target_not_empty",
        )
    stores = sorted({name.split("/", 1)[0] for name in manifest["sha256"] if "/" in name})
    data_dir.mkdir(parents=True, exist_ok=True)
    aside = data_dir / f"replaced-{dt.datetime.now(dt.UTC).strftime('%Y%m%dT%H%M%SZ')}"
    if kind == "sqlite":
        _restore_sqlite(src / manifest["database"]["file"], engine, aside if occupied else None)
    else:
        _restore_pg(src / manifest["database"]["file"], engine, clean=bool(occupied))
    for store in (*STORES, "exports"):
        target = data_dir / store
        if target.is_dir() and any(_walk(target)):  # only with force (see _occupied): keep it, out of the way
            aside.mkdir(exist_ok=True)
            os.replace(target, aside / store)
        elif target.is_dir():
            shutil.rmtree(target)  # empty folders only
        if store not in stores:
            continue
        staged = Path(tempfile.mkdtemp(prefix=f".{store}.restoring-", dir=data_dir))
        try:
            shutil.copytree(src / store, staged, dirs_exist_ok=True)
            os.replace(staged, target)
        except BaseException:
            shutil.rmtree(staged, ignore_errors=True)
            raise
    return manifest


def _occupied(engine: Engine, data_dir: Path) -> list[str]:
    """What already holds data at the target (empty list: nothing)."""
    found = []
    try:
        tables = sa.inspect(engine).get_table_names()
    except sa.exc.OperationalError as exc:
        raise BackupError(f"cannot open the target database {engine.url!r}: {exc.orig}") from None
    if tables:
        found.append(
            f"the database {engine.url.render_as_string(hide_password=True)} has {len(tables)} tables"
        )
    for store in (*STORES, "exports"):
        folder = data_dir / store
        if folder.is_dir() and any(_walk(folder)):
            found.append(f"{folder} is not empty")
    return found


def _restore_sqlite(copy: Path, engine: Engine, aside: Path | None) -> None:
    """Put the backup's SQLite file at the engine's path; a file already there moves into ``aside`` (it held data:
    ``force``), or is removed when ``aside`` is None (it had no tables: an empty file the target check opened)."""
    target = engine.url.database
    if not target or target == ":memory:":
        raise BackupError("restore needs a SQLite file URL (sqlite:///PATH), not an in-memory database")
    target_path = Path(target).resolve()
    engine.dispose()  # no pooled connection of ours keeps the old file open
    target_path.parent.mkdir(parents=True, exist_ok=True)
    staged = target_path.with_name(f".{target_path.name}.restoring")
    staged.unlink(missing_ok=True)  # left by a restore that was killed
    sqlite_copy(copy, staged)
    for suffix in ("", "-wal", "-shm"):
        old = target_path.with_name(target_path.name + suffix)
        if not old.exists():
            continue
        if aside is None:
            old.unlink()
        else:
            aside.mkdir(parents=True, exist_ok=True)
            os.replace(old, aside / old.name)
    os.replace(staged, target_path)


def _restore_pg(dump: Path, engine: Engine, clean: bool) -> None:
    cmd = [_pg_tool("pg_restore"), "--no-owner", "--no-privileges", "--exit-on-error", "--single-transaction"]
    if clean:
        cmd += ["--clean", "--if-exists"]
    engine.dispose()
    _run_pg([*cmd, "--dbname", _libpq_uri(engine.url), str(dump)], engine.url, "pg_restore")


# -- helpers --------------------------------------------------------------------------------------------------------


def _walk(root: Path) -> Iterator[Path]:
    """Regular files under ``root`` in a stable order, skipping names that start with ``.`` (temporary files of
    atomic writes, partial backups) and symbolic links."""
    for dirpath, dirnames, filenames in os.walk(root):
        dirnames[:] = sorted(d for d in dirnames if not d.startswith("."))
        for name in sorted(filenames):
            path = Path(dirpath) / name
            if not name.startswith(".") and path.is_file() and not path.is_symlink():
                yield path


def _copy_hashed(src: Path, dst: Path, on_chunk: Callable[[int], None]) -> tuple[str, int]:
    """Copy ``src`` to ``dst`` (metadata too) hashing what was copied; ``(sha256, bytes)``."""
    dst.parent.mkdir(parents=True, exist_ok=True)
    digest = hashlib.sha256()
    size = 0
    with open(src, "rb") as fin, open(dst, "wb") as fout:
        for chunk in iter(lambda: fin.read(_CHUNK), b""):
            digest.update(chunk)
            fout.write(chunk)
            size += len(chunk)
            on_chunk(len(chunk))
        fout.flush()
        os.fsync(fout.fileno())
    shutil.copystat(src, dst)
    return digest.hexdigest(), size


def _write_json(path: Path, value: dict) -> None:
    with open(path, "w", encoding="utf-8") as fh:
        json.dump(value, fh, indent=2, sort_keys=True)
        fh.write("\n")
        fh.flush()
        os.fsync(fh.fileno())


def is_inside(path: Path, folder: Path) -> bool:
    """``path`` is ``folder`` or under it (both resolved)."""
    return path == folder or folder in path.parents


def _ufg_version() -> str:
    with contextlib.suppress(Exception):
        return version("ufg")
    return "unknown"


def _pg_tool(name: str) -> str:
    """``pg_dump`` / ``pg_restore``: on ``PATH``, else the newest of Debian's ``/usr/lib/postgresql/*/bin``."""
    found = shutil.which(name)
    if found:
        return found
    versions = {Path(p).parts[-3]: p for p in glob.glob(f"/usr/lib/postgresql/*/bin/{name}")}
    if versions:
        return versions[max(versions, key=lambda v: int(v) if v.isdigit() else 0)]
    raise BackupError(
        f"{name} is not installed: PostgreSQL backups use PostgreSQL's own tools (Debian: apt install "
        "postgresql-client)",
        code="no_pg_tools",
    )


def _libpq_uri(url: sa.engine.URL) -> str:
    """The SQLAlchemy URL as a libpq URI without the password (that goes in ``PGPASSWORD``, not on the command
    line, where ``ps`` would show it)."""
    return url.set(drivername="postgresql", password=None).render_as_string(hide_password=False)


def _run_pg(cmd: list[str], url: sa.engine.URL, what: str) -> None:
    env = dict(os.environ)
    if url.password:
        env["PGPASSWORD"] = str(url.password)
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, check=False)
    if proc.returncode != 0:
        raise BackupError(f"{what} failed (exit {proc.returncode}): {proc.stderr.strip()[-600:]}", code=what)
