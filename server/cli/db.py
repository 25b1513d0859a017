"""``ufg db ...``, ``ufg export ...`` and ``ufg import dexfuncgrasp DIR``.

- ``ufg db upgrade [--revision REV]`` creates or migrates the database at ``UFG_DATABASE_URL`` (default
  ``<UFG_DATA_DIR>/ufg.sqlite3``); ``ufg db downgrade [--revision -1]``; ``ufg db current``; ``ufg db history``;
  ``ufg db create-user NAME --role admin|reviewer|annotator`` (prints the API token once); ``ufg db check-files``
  (verifies every stored file's SHA-256).
- ``ufg db backup DEST [--with-exports]`` (a consistent copy while the server runs), ``ufg db check-backup SRC``,
  ``ufg db restore SRC [--force]`` (``annotation_db.backup``).
- ``ufg export --hand H [--category C] [--part P] [--lift-passed] [--status accepted[,imported...]] --format parquet|npz|jsonl|unifucgrasp
  --out DIR [--split 0.85] [--seed N] [--overwrite] [--job]``.
- ``ufg import dexfuncgrasp DIR [--hand shadow]``.
- ``ufg import unifucgrasp DIR [--hand shadow|inspire|hnu]``.

Every command takes ``--db URL`` to override the settings.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
from pathlib import Path
from typing import Any

from tqdm import tqdm

from annotation_db.engine import check_migrated, make_engine, session_scope
from server.core.config import ASSETS_DIR, get_settings
from server.errors import NotFoundError, UserError

# `ufg --help` imports every command module (server/cli/__init__.py, start-up): a handler imports inside itself
# what this module does not load at its top (tests/test_lazy_imports.py).


def _engine(args: argparse.Namespace):
    return make_engine(getattr(args, "db", None))


def _add_db_option(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--db", metavar="URL", help="database URL (default: UFG_DATABASE_URL or the data dir's SQLite)"
    )


def register(subparsers) -> None:
    db = subparsers.add_parser("db", help="create, migrate and inspect the annotation database")
    dbsub = db.add_subparsers(dest="db_command", metavar="ACTION", required=True)
    p = dbsub.add_parser("upgrade", help="create or migrate the database to the newest schema")
    p.add_argument("--revision", default="head")
    _add_db_option(p)
    p.set_defaults(func=cmd_upgrade)
    p = dbsub.add_parser("downgrade", help="step the schema back (default: one revision)")
    p.add_argument("--revision", default="-1")
    _add_db_option(p)
    p.set_defaults(func=cmd_downgrade)
    p = dbsub.add_parser("current", help="print the database's schema revision")
    _add_db_option(p)
    p.set_defaults(func=cmd_current)
    p = dbsub.add_parser("history", help="list the migrations")
    p.set_defaults(func=cmd_history)
    p = dbsub.add_parser("check-files", help="verify the SHA-256 of every file in the file store")
    _add_db_option(p)
    p.set_defaults(func=cmd_check_files)
    p = dbsub.add_parser(
        "backup", help="copy the database and the data folder's stores into a new folder (safe while serving)"
    )
    p.add_argument("dest", type=Path, help="a new (or empty) folder outside the data folder")
    p.add_argument("--with-exports", action="store_true", help="also copy the data folder's exports/")
    p.add_argument(
        "--link-dest",
        type=Path,
        metavar="PREV",
        help="an earlier backup on the same disk: hard-link the file-store blobs it holds instead of copying",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    p.add_argument("--json", action="store_true", help="print the manifest as JSON")
    _add_db_option(p)
    p.set_defaults(func=cmd_backup)
    p = dbsub.add_parser("check-backup", help="re-hash a backup's files against its manifest")
    p.add_argument("src", type=Path)
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    p.set_defaults(func=cmd_check_backup)
    p = dbsub.add_parser(
        "restore", help="restore a backup into an empty data folder and database (stop the server first)"
    )
    p.add_argument("src", type=Path)
    p.add_argument(
        "--force",
        action="store_true",
        help="the target holds data: move it into <data>/replaced-<time>/ first",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    _add_db_option(p)
    p.set_defaults(func=cmd_restore)
    p = dbsub.add_parser("create-user", help="add a user and print their first API token")
    p.add_argument("name")
    p.add_argument("--role", required=True, choices=("admin", "reviewer", "annotator"))
    _add_db_option(p)
    p.set_defaults(func=cmd_create_user)

    ex = subparsers.add_parser(
        "export", help="export a training set (Parquet, NPZ, JSONL or UniFucGrasp .npy)"
    )
    ex.add_argument("--hand", required=True, help="robot hand name")
    ex.add_argument("--category", help="only this object category")
    ex.add_argument(
        "--part", help="only grasps with a contact on this functional part (e.g. trigger, handle)"
    )
    ex.add_argument(
        "--lift-passed", action="store_true",
        help="only grasps whose stored lift test passed (`ufg sim relift --apply` brings old verdicts up to date)",
    )  # fmt: skip
    ex.add_argument(
        "--status", default="accepted", help="grasp statuses, comma-separated (default: accepted)"
    )
    ex.add_argument("--source", choices=("human", "generated", "imported", "model"),
                    help="only grasps from this source (default: any)")  # fmt: skip
    ex.add_argument("--format", required=True, choices=("parquet", "npz", "jsonl", "unifucgrasp"))
    ex.add_argument(
        "--out", required=True, type=Path, help="output folder (must be empty or an earlier export)"
    )
    ex.add_argument("--split", type=float, default=0.85, help="train fraction of objects per category")
    ex.add_argument("--seed", type=int, default=0, help="split seed (stored in the manifest)")
    ex.add_argument("--overwrite", action="store_true", help="replace an earlier export in --out")
    ex.add_argument(
        "--allow-empty",
        action="store_true",
        help="write an empty set when no grasp matches (default: an error)",
    )
    ex.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    ex.add_argument("--job", action="store_true", help="record the run as an export job (as the API does)")
    _add_db_option(ex)
    ex.set_defaults(func=cmd_export)

    im = subparsers.add_parser("import", help="import grasps from another dataset")
    imsub = im.add_subparsers(dest="import_command", metavar="SOURCE", required=True)
    p = imsub.add_parser(
        "dexfuncgrasp", help="DexFuncGrasp GraspIt XML grasps (Shadow Hand) -> status imported"
    )
    p.add_argument("dir", type=Path)
    p.add_argument("--hand", default="shadow", help="our Shadow hand's name (default: shadow)")
    _add_db_option(p)
    p.set_defaults(func=cmd_import_dexfuncgrasp)
    p = imsub.add_parser(
        "unifucgrasp", help="UniFucGrasp .npy grasps (their training layout, 3 hands) -> status imported"
    )
    p.add_argument("dir", type=Path)
    p.add_argument(
        "--hand", choices=("shadow", "inspire", "hnu"), help="only this hand's files (default: all)"
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    _add_db_option(p)
    p.set_defaults(func=cmd_import_unifucgrasp)


def _migrate(step, engine, revision: str) -> str | None:
    """Run an Alembic step; a revision Alembic cannot resolve (a typo, below the first one) is the user's error."""
    from alembic.util import CommandError

    try:
        return step(engine, revision)
    except CommandError as exc:
        raise UserError(
            f"cannot migrate to revision {revision!r}: {exc} (see `ufg db history` and `ufg db current`)",
            code="bad_revision",
        ) from None


def cmd_upgrade(args: argparse.Namespace) -> int:
    from annotation_db.migrate import upgrade

    engine = _engine(args)
    print(f"database at revision {_migrate(upgrade, engine, args.revision)}")
    return 0


def cmd_downgrade(args: argparse.Namespace) -> int:
    from annotation_db.migrate import downgrade

    engine = _engine(args)
    print(f"database at revision {_migrate(downgrade, engine, args.revision) or 'base (empty)'}")
    return 0


def cmd_current(args: argparse.Namespace) -> int:
    from annotation_db.migrate import current_revision, head_revision

    engine = _engine(args)
    current = current_revision(engine)
    head = head_revision()
    state = "up to date" if current == head else f"behind (newest is {head}): run `ufg db upgrade`"
    print(f"{current or 'none (empty database)'} - {state}")
    return 0


def cmd_history(args: argparse.Namespace) -> int:
    from annotation_db.migrate import history

    for rev, down, doc in history():
        print(f"{rev} (after {down or 'empty'}): {doc.splitlines()[0] if doc else ''}")
    return 0


def cmd_check_files(args: argparse.Namespace) -> int:
    from annotation_db.filestore import FileStore
    from annotation_db.queries import verify_files

    engine = _engine(args)
    check_migrated(engine)
    store = FileStore(get_settings().file_store)
    with session_scope(engine, readonly=True) as s:
        bad = verify_files(s, store)
    if bad:
        raise UserError(
            f"{len(bad)} stored files are missing or corrupt in {store.root}: {', '.join(bad[:5])}",
            code="checksum",
        )
    print(f"all stored files match their SHA-256 ({store.root})")
    return 0


@contextlib.contextmanager
def _byte_progress(enabled: bool, desc: str):
    """A progress callback ``(done, total, what)`` drawing a tqdm bar in bytes on stderr from the first byte on
    (None when disabled), so a command refused before any copying prints only its error."""
    if not enabled:
        yield None
        return
    bars: list[Any] = []  # tqdm bars

    def update(done: int, total: int, _what: str) -> None:
        if not bars:
            bars.append(tqdm(total=total, unit="B", unit_scale=True, file=sys.stderr, desc=desc, leave=False))
        bar = bars[0]
        bar.total = total
        bar.update(done - bar.n)

    try:
        yield update
    finally:
        for bar in bars:
            bar.close()


def _summary(manifest: dict) -> str:
    counts = manifest["counts"]
    by_status = ", ".join(f"{n} {s}" for s, n in sorted(counts["grasps"].items())) or "none"
    stores = manifest.get("stores", {})
    n_files = sum(v["files"] for v in stores.values())
    n_bytes = sum(v["bytes"] for v in stores.values())
    return (
        f"{counts['grasps_total']} grasps ({by_status}), {counts['users']} users, {counts['hands']} hands, "
        f"{counts['objects']} objects; {n_files} store files ({n_bytes / 1e6:.1f} MB); "
        f"{manifest['database']['kind']} at schema {manifest['database']['revision']}, "
        f"taken {manifest['created_at']}"
    )


def cmd_backup(args: argparse.Namespace) -> int:
    from annotation_db.backup import backup

    engine = _engine(args)
    with _byte_progress(not args.no_progress, "backup") as progress:
        manifest = backup(
            engine,
            get_settings().resolved_data_dir,
            args.dest,
            with_exports=args.with_exports,
            progress=progress,
            link_dest=args.link_dest,
        )
    if args.json:
        print(json.dumps(manifest, indent=2, sort_keys=True))
    else:
        print(f"backup of {_summary(manifest)} -> {args.dest.expanduser().resolve()}")
    return 0


def cmd_check_backup(args: argparse.Namespace) -> int:
    from annotation_db.backup import check_backup

    with _byte_progress(not args.no_progress, "check") as progress:
        manifest = check_backup(args.src, progress=progress)
    print(f"backup intact: {_summary(manifest)} ({len(manifest['sha256'])} files re-hashed)")
    return 0


def cmd_restore(args: argparse.Namespace) -> int:
    from annotation_db.backup import restore
    from annotation_db.migrate import head_revision

    engine = _engine(args)
    with _byte_progress(not args.no_progress, "restore") as progress:
        manifest = restore(
            args.src, engine, get_settings().resolved_data_dir, force=args.force, progress=progress
        )
    print(f"restored {_summary(manifest)}")
    if manifest["database"]["revision"] != head_revision():
        print("the backup's schema is older than this ufg's: run `ufg db upgrade` before `ufg serve`")
    return 0


def cmd_create_user(args: argparse.Namespace) -> int:
    from annotation_db.queries import create_user

    engine = _engine(args)
    check_migrated(engine)
    with session_scope(engine) as s:
        user, token = create_user(s, args.name, args.role)
    print(f"user {user.name} ({user.role}) created; API token (shown once): {token}")
    return 0


def _statuses(text: str) -> tuple[str, ...]:
    return tuple(s.strip() for s in text.split(",") if s.strip())


def cmd_export(args: argparse.Namespace) -> int:
    from annotation_db.export import ExportQuery, export_dataset
    from annotation_db.export.jobs import create_export_job, run_export_job
    from annotation_db.filestore import FileStore

    engine = _engine(args)
    check_migrated(engine)
    query = ExportQuery(
        hand=args.hand,
        fmt=args.format,
        category=args.category,
        statuses=_statuses(args.status),
        ratio=args.split,
        seed=args.seed,
        allow_empty=args.allow_empty,
        part=args.part,
        lift_passed=True if args.lift_passed else None,
        source=args.source,
    )
    store = FileStore(get_settings().file_store)
    if args.job:
        with session_scope(engine) as s:
            job_id = create_export_job(s, query, args.out.expanduser().resolve()).id
        job = run_export_job(engine, job_id, overwrite=args.overwrite, store=store)
        if job.status != "done":
            raise UserError(f"export job {job_id} failed: {job.error}", code="export_failed")
        print(f"export job {job_id} done: {job.rows_done} grasps -> {job.out_dir}")
        return 0
    result = export_dataset(
        engine, args.out, query, progress_bar=not args.no_progress, overwrite=args.overwrite, store=store
    )
    counts = result.manifest["counts"]["grasps"]
    print(
        f"exported {result.rows} grasps of {args.hand} ({counts['train']} train, {counts['test']} test) "
        f"as {args.format} -> {result.out_dir}"
    )
    return 0


def _ensure_hand(session, name: str, store) -> None:
    from annotation_db.queries import get_hand, register_hand_folder

    try:
        get_hand(session, name)
        return
    except NotFoundError:
        pass
    for folder in (get_settings().hand_store / name, ASSETS_DIR / "hands" / name):
        if (folder / "hand.toml").is_file():
            register_hand_folder(session, folder, store=store)
            print(f"registered hand {name} from {folder}", file=sys.stderr)
            return
    raise NotFoundError(
        f"hand {name!r} is not in the database and has no hand.toml in the hand store or assets/hands"
    )


def cmd_import_dexfuncgrasp(args: argparse.Namespace) -> int:
    from annotation_db.dexfuncgrasp import import_dexfuncgrasp
    from annotation_db.filestore import FileStore

    if not args.dir.is_dir():  # before the hand is registered (and said so) in a transaction that rolls back
        raise NotFoundError(f"not a folder: {args.dir} (give the folder that holds the GraspIt .xml files)")
    engine = _engine(args)
    check_migrated(engine)
    with session_scope(engine) as s:
        _ensure_hand(s, args.hand, FileStore(get_settings().file_store))
        result = import_dexfuncgrasp(s, args.dir, hand=args.hand)
    print(
        json.dumps(
            {
                "imported": result.imported,
                "objects_created": result.objects_created,
                "skipped": result.skipped,
            },
            indent=2,
        )
    )
    return 0


def cmd_import_unifucgrasp(args: argparse.Namespace) -> int:
    from annotation_db.filestore import FileStore
    from annotation_db.unifucgrasp import hands_in_folder, import_unifucgrasp

    if not args.dir.is_dir():
        raise NotFoundError(
            f"not a folder: {args.dir} (give the folder that holds the UniFucGrasp .npy files)"
        )
    engine = _engine(args)
    check_migrated(engine)
    store = FileStore(get_settings().file_store)
    with session_scope(engine) as s:
        for hand in [args.hand] if args.hand else hands_in_folder(args.dir):
            _ensure_hand(s, hand, store)
        result = import_unifucgrasp(
            s, args.dir, hand=args.hand, store=store, progress_bar=not args.no_progress
        )
    print(
        json.dumps(
            {
                "imported": result.imported,
                "objects_created": result.objects_created,
                "skipped": result.skipped,
                "max_tip_residual_mm": round(result.max_tip_residual_mm, 3),
            },
            indent=2,
        )
    )
    return 0
