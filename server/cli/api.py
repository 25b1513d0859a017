"""``ufg serve``, ``ufg users ...``, ``ufg replay FILE``, ``ufg capture --camera N``.

- ``ufg serve [--host 127.0.0.1] [--port 8000] [--viewer-port 8080] [--no-viewer] [--workers N]``: the studio (API +
  stream + viewer; ``--workers N``: live sessions' pipelines in N worker processes, ``UFG_SESSION_WORKERS``). The embedded SQLite is migrated on first start (said so); another database must be migrated
  (``ufg db upgrade``). Bundled hands and objects are registered on first start; on a database with no user, user
  ``admin`` is created and its token printed once.
- ``ufg users add NAME --role admin|reviewer|annotator`` (prints the token once), ``ufg users list``,
  ``ufg users token NAME [--revoke-others]``, ``ufg users revoke NAME``, ``ufg users disable|enable NAME``.
- ``ufg replay FILE --url URL --token T --hand H --object O [--rate 30]``: stream a recording (``.npy``, our JSON,
  MediaPipe JSON) to a new session; prints force closure and latency.
- ``ufg capture [--camera N | --video FILE] --url URL --token T --hand H --object O``: the same from a webcam or a
  video file, tracked by MediaPipe 0.10.21 in ``server.capture_client``. That MediaPipe pins numpy<2, so it runs in
  ``.venv-capture`` (``make capture-venv``) as a child process; in this process only if MediaPipe imports here.

``--token`` defaults to ``UFG_TOKEN``; ``--url`` to ``UFG_URL`` or ``http://127.0.0.1:8000``.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import pathlib
import signal
import socket
import subprocess
import sys
from typing import TYPE_CHECKING

import sqlalchemy as sa

from annotation_db.engine import session_scope
from server.capture_client import add_capture_options, run_capture
from server.client import StudioClient, replay
from server.core.config import get_settings
from server.errors import UserError
from server.human.io import read_keypoints

# `ufg --help` imports every command module (server/cli/__init__.py, start-up): a handler imports inside itself
# what this module does not load at its top (tests/test_lazy_imports.py).

if TYPE_CHECKING:
    from server.core.config import Settings


def register(subparsers) -> None:
    p = subparsers.add_parser("serve", help="run the studio: REST API, live stream and viewer")
    p.add_argument("--host", default=None, help="interface to listen on (default 127.0.0.1, UFG_HOST)")
    p.add_argument("--port", type=int, default=None, help="API port (default 8000, UFG_PORT)")
    p.add_argument("--viewer-port", type=int, default=None, help="viser viewer port (default 8080)")
    p.add_argument("--no-viewer", action="store_true", help="do not start the 3-D viewer")
    p.add_argument("--workers", type=int, default=None, metavar="N",
                   help="live sessions' pipelines in N worker processes (0 = in the server process; default "
                   "UFG_SESSION_WORKERS, 0)")  # fmt: skip
    p.add_argument("--log-level", default="info", choices=("critical", "error", "warning", "info", "debug"))
    p.set_defaults(func=cmd_serve)

    u = subparsers.add_parser("users", help="manage studio users and API tokens")
    usub = u.add_subparsers(dest="users_command", metavar="ACTION", required=True)
    q = usub.add_parser("add", help="add a user and print their API token (shown once)")
    q.add_argument("name")
    q.add_argument("--role", required=True, choices=("admin", "reviewer", "annotator"))
    q.set_defaults(func=cmd_users_add)
    q = usub.add_parser("list", help="list users")
    q.add_argument("--json", action="store_true")
    q.set_defaults(func=cmd_users_list)
    q = usub.add_parser("token", help="issue a new API token for a user (shown once)")
    q.add_argument("name")
    q.add_argument("--revoke-others", action="store_true", help="revoke the user's other tokens first")
    q.set_defaults(func=cmd_users_token)
    q = usub.add_parser("revoke", help="revoke every token of a user")
    q.add_argument("name")
    q.set_defaults(func=cmd_users_revoke)
    for action, active in (("disable", False), ("enable", True)):
        q = usub.add_parser(
            action, help=f"{action} a user (their tokens {'work' if active else 'stop working'})"
        )
        q.add_argument("name")
        q.set_defaults(func=cmd_users_active, active=active)

    r = subparsers.add_parser("replay", help="stream a keypoint recording to the studio (live session)")
    r.add_argument("file", help="keypoints: .npy (T x 21 x 3 m), our JSON or MediaPipe Tasks JSON")
    _client_options(r)
    r.add_argument(
        "--rate", type=float, default=30.0, help="frames per second (default 30; 0 = as fast as possible)"
    )
    r.add_argument(
        "--frame", default=None, choices=("camera", "world", "wrist"), help="override the file's frame"
    )
    r.add_argument("--binary", action="store_true", help="send the compact binary frames")
    r.set_defaults(func=cmd_replay)

    c = subparsers.add_parser(
        "capture",
        help="track a hand on a webcam or in a video (MediaPipe) and stream it to the studio",
        description="Track a hand with MediaPipe 0.10.21 (legacy Hands, bundled model) and stream it to a new live "
        "session; prints force closure and latency once a second. MediaPipe runs in .venv-capture (make "
        "capture-venv): it pins numpy<2, the studio needs numpy>=2.",
    )

    add_capture_options(c)
    c.set_defaults(func=cmd_capture)


def _client_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--url", default=os.environ.get("UFG_URL", "http://127.0.0.1:8000"), help="studio URL")
    p.add_argument("--token", default=os.environ.get("UFG_TOKEN"), help="API token (default: UFG_TOKEN)")
    p.add_argument("--hand", required=True, help="robot hand (e.g. inspire, shadow, inspire_left)")
    p.add_argument("--object", required=True, help="object (e.g. bottle_small)")
    p.add_argument("--calibration", default="active", help="'active', 'default' or a version number")
    p.add_argument(
        "--handedness", default=None, choices=("right", "left"), help="override the human hand side"
    )
    p.add_argument(
        "--keep", action="store_true", help="leave the session open at the end (to capture from it)"
    )
    p.add_argument("--json", action="store_true", help="print one JSON line per reply and a JSON summary")


# -- serve -------------------------------------------------------------------------------------------------------
def _settings(args: argparse.Namespace):
    settings = get_settings()
    updates = {}
    if getattr(args, "workers", None) is not None:
        if args.workers < 0:
            raise UserError("--workers must be 0 (in process) or more", code="bad_workers")
        updates["session_workers"] = args.workers
    for key in ("host", "port", "viewer_port"):
        value = getattr(args, key, None)
        if value is not None:
            updates[key] = value
    if getattr(args, "no_viewer", False):
        updates["viewer"] = False
    return settings.model_copy(update=updates) if updates else settings


def _viewer_line(host: str, port: int) -> str:
    """The viewer's address as `ufg serve` prints it; viser silently takes the next free port when ``port`` is busy."""
    with socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET) as probe:
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            probe.bind((host, port))
        except OSError:
            return (
                f"viewer:  port {port} is busy: the viewer takes the next free one (viser's banner below, "
                f"GET /api/health -> viewer_url)"
            )
    return f"viewer:  http://{host}:{port}/"


def cmd_serve(args: argparse.Namespace) -> int:
    settings = _settings(args)
    if not 0 < settings.port < 65536 or not 0 < settings.viewer_port < 65536:
        raise UserError("ports must be between 1 and 65535", code="bad_port")
    if settings.backup_dir is not None:
        from server.studio.backup_schedule import check_settings

        check_settings(
            settings.resolved_data_dir,
            settings.backup_dir,
            settings.backup_interval_h * 3600.0,
            settings.backup_keep,
        )
    from annotation_db.datalock import hold

    data_lock = hold(settings.resolved_data_dir, exclusive=False, what="start the server")  # see datalock
    try:
        return _serve(args, settings)
    finally:
        data_lock.close()


def _serve(args: argparse.Namespace, settings: Settings) -> int:
    import uvicorn

    from server.api.app import create_app
    from server.api.server import uvicorn_config
    from server.grasp import polar
    from server.studio.core import StartupReport, bootstrap, prepare_database

    report = StartupReport()
    engine = prepare_database(settings, report)
    try:
        if report.backed_up_to:
            print(
                f"database: copied the embedded SQLite as it was to {report.backed_up_to} before migrating it"
            )
        if report.migrated_to:
            print(
                f"database: created/migrated the embedded SQLite at {settings.db_url} to revision "
                f"{report.migrated_to}" + ("" if report.backed_up_to else " (first start)")
            )
        else:
            print(
                f"database: {engine.url.render_as_string(hide_password=True)} at revision {report.revision}"
            )
        bootstrap(engine, settings, report)
    finally:
        engine.dispose()
    if report.hands:
        print(f"registered hands: {', '.join(report.hands)}")
    if report.objects:
        print(f"registered objects: {', '.join(report.objects)}")
    if report.ended_sessions:
        print(f"ended {report.ended_sessions} session(s) left open by the previous run")
    for w in report.warnings:
        print(f"warning: {w}", file=sys.stderr)
    if not polar.AVAILABLE:
        print(
            f"note: {polar.LIBRARY.name} is not built (`make polar` with a C compiler): force closure gives the "
            "same answers, ~2.5x slower",
            file=sys.stderr,
        )
    if report.admin_token:
        print("created user 'admin' (role admin). Its API token, shown only this once:")
        print(f"  {report.admin_token}")
    else:
        print(
            "admin token: printed on the first start only; lost it? `ufg users token admin --revoke-others`"
        )
    base = f"http://{settings.host}:{settings.port}"
    print(f"studio:  {base}/\nAPI:     {base}/api  (OpenAPI docs: {base}/docs)")
    if settings.viewer:
        print(_viewer_line(settings.host, settings.viewer_port))
    if settings.session_workers:
        print(f"live sessions: in {settings.session_workers} session worker processes (--workers)")
    if settings.backup_dir is not None:
        print(
            f"backups: every {settings.backup_interval_h:g} h into {settings.backup_dir.expanduser().resolve()}, "
            f"keeping the newest {settings.backup_keep}"
        )
    else:
        print("backups: off (set UFG_BACKUP_DIR, or run `ufg db backup DEST`)")
    sys.stdout.flush()
    app = create_app(settings)
    server = uvicorn.Server(uvicorn_config(app, settings.host, settings.port, log_level=args.log_level))
    server.run()
    return 0


# -- users -------------------------------------------------------------------------------------------------------
def _db():
    from server.studio.core import prepare_database

    return prepare_database(get_settings())


def cmd_users_add(args: argparse.Namespace) -> int:
    from annotation_db.queries import create_user

    engine = _db()
    with session_scope(engine) as s:
        user, token = create_user(s, args.name, args.role)
        print(f"created user {user.name!r} (role {user.role}). API token, shown only this once:")
        print(token)
    engine.dispose()
    return 0


def cmd_users_list(args: argparse.Namespace) -> int:
    from annotation_db.models import User
    from server.studio.views import user_view

    engine = _db()
    with session_scope(engine, readonly=True) as s:
        users = [user_view(u) for u in s.scalars(sa.select(User).order_by(User.id))]
    engine.dispose()
    if args.json:
        print(json.dumps(users, indent=1))
    else:
        for u in users:
            print(f"{u['id']:4d}  {u['name']:24} {u['role']:10} {'active' if u['active'] else 'disabled'}")
    return 0


def cmd_users_token(args: argparse.Namespace) -> int:
    from annotation_db.queries import get_user, issue_token, revoke_tokens

    engine = _db()
    with session_scope(engine) as s:
        user = get_user(s, args.name)
        if args.revoke_others:
            print(f"revoked {revoke_tokens(s, user)} token(s) of {user.name!r}")
        token = issue_token(s, user, label="cli")
        print(f"new API token for {user.name!r}, shown only this once:")
        print(token)
    engine.dispose()
    return 0


def cmd_users_revoke(args: argparse.Namespace) -> int:
    from annotation_db.queries import get_user, revoke_tokens

    engine = _db()
    with session_scope(engine) as s:
        print(f"revoked {revoke_tokens(s, get_user(s, args.name))} token(s) of {args.name!r}")
    engine.dispose()
    return 0


def cmd_users_active(args: argparse.Namespace) -> int:
    from annotation_db.queries import audit, get_user

    engine = _db()
    with session_scope(engine) as s:
        user = get_user(s, args.name)
        user.active = args.active
        audit(s, None, "user.update", "user", user.id, {"active": args.active})
    engine.dispose()
    print(f"user {args.name!r} {'enabled' if args.active else 'disabled'}")
    return 0


# -- replay / capture --------------------------------------------------------------------------------------------
def _open_session(args: argparse.Namespace, handedness: str, mode: str):
    if not args.token:
        raise UserError("an API token is needed: --token T or UFG_TOKEN", code="no_token")
    calibration: int | str = args.calibration
    if isinstance(calibration, str) and calibration.isdigit():
        calibration = int(calibration)
    client = StudioClient(args.url, args.token)
    session = client.create_session(
        args.hand, args.object, calibration=calibration, handedness=handedness, mode=mode
    )
    return client, session


def _printer(args: argparse.Namespace, every: int):
    count = [0]

    def on_reply(msg: dict) -> None:
        count[0] += 1
        if args.json:
            print(
                json.dumps(
                    {
                        k: msg.get(k)
                        for k in (
                            "seq",
                            "force_closure",
                            "epsilon",
                            "latency_ms",
                            "error",
                            "fingers",
                            "penetration",
                        )
                        if k in msg
                    }
                )
            )
        elif "error" in msg:
            print(f"frame {msg.get('seq')}: error {msg['error']['code']}: {msg['error']['reason']}")
        elif count[0] % every == 0:
            fc = "FORCE CLOSURE" if msg["force_closure"] else "no closure"
            print(
                f"frame {msg['seq']:5d}: {fc:13} eps {msg['epsilon']:.4f}  contacts {len(msg['contacts']):2d}  "
                f"server {msg['latency_ms']:.2f} ms"
            )

    return on_reply


def _finish(args: argparse.Namespace, client, session: dict, stats) -> None:
    summary = {"session": session["id"], **stats.to_dict()}
    if args.json:
        print(json.dumps(summary))
    else:
        reopened = f"; stream reopened {stats.reconnects} time(s), {stats.resent} frame(s) sent again"
        print(
            f"session {session['id']}: {stats.replies} replies / {stats.sent} frames, {stats.errors} errors, "
            f"{stats.dropped} dropped, force closure in {stats.force_closure} frames (max eps "
            f"{stats.max_epsilon:.4f}); round trip p50 {stats.percentile(50):.2f} ms, p99 "
            f"{stats.percentile(99):.2f} ms; {stats.rate:.1f} frames/s{reopened if stats.reconnects else ''}"
        )
    if args.keep:
        print(f"session {session['id']} left open: capture with POST /api/sessions/{session['id']}/captures")
    else:
        client.close_session(session["id"])


def cmd_replay(args: argparse.Namespace) -> int:
    recording = read_keypoints(args.file, handedness=args.handedness)
    valid = [i for i in range(recording.n_frames) if i not in recording.errors]
    if not valid:
        raise UserError(f"{args.file}: no frame with a hand in it", code="empty")
    frames = recording.keypoints[valid]
    client, session = _open_session(args, recording.handedness, "replay")
    try:
        rate = args.rate if args.rate and args.rate > 0 else None
        print(
            f"session {session['id']}: {args.hand} on {args.object}, {len(frames)} frames "
            f"({recording.source}, {recording.frame} frame, {recording.handedness} hand) at "
            f"{f'{rate:g} frames/s' if rate else 'full speed'}"
        )
        frame = args.frame or recording.frame

        def open_stream():
            return client.stream(session["id"], frame=frame, handedness=recording.handedness)

        with open_stream() as stream:
            stats = replay(
                stream,
                frames,
                rate=rate,
                on_reply=_printer(args, max(1, int(rate or 30))),
                binary=args.binary,
                reopen=open_stream,
                log=lambda line: print(line, file=sys.stderr, flush=True),
            )
        _finish(args, client, session, stats)
    finally:
        client.close()
    return 0


def capture_python() -> str | None:
    """The interpreter that runs ``server.capture_client``: ``UFG_CAPTURE_PYTHON``, else the repository's
    ``.venv-capture/bin/python`` (``make capture-venv``); None when neither exists or ``UFG_CAPTURE_PYTHON`` is set
    to the empty string (no capture venv)."""
    override = os.environ.get("UFG_CAPTURE_PYTHON")
    if override == "":  # set and empty: do not use a capture venv at all
        return None
    if override:
        if not os.access(override, os.X_OK):
            raise UserError(f"UFG_CAPTURE_PYTHON={override} is not an executable", code="missing_extra")
        return override
    root = pathlib.Path(__file__).resolve().parents[2]
    candidate = root / ".venv-capture" / "bin" / "python"
    return str(candidate) if candidate.exists() else None


def _mediapipe_here() -> bool:
    """True when this interpreter itself can run legacy MediaPipe Hands (never with the studio's numpy>=2)."""
    if importlib.util.find_spec("mediapipe") is None:
        return False
    try:
        from mediapipe.python.solutions import hands  # noqa: F401
    except Exception:  # noqa: BLE001 - an install next to numpy 2 fails at import with one of many errors
        return False
    return True


def cmd_capture(args: argparse.Namespace) -> int:
    """Run :mod:`server.capture_client`: in this process when MediaPipe imports here, else in ``.venv-capture``
    as a child process that owns the camera (Ctrl-C here is passed on to it once; it closes the session)."""
    if _mediapipe_here():
        return run_capture(args)
    python = capture_python()
    if python is None:
        raise UserError(
            "ufg capture needs MediaPipe 0.10.21 (the last one with its hand model), which requires numpy<2 and so "
            "cannot be installed next to the studio (numpy>=2; so there is no pip install 'ufg-studio[capture]'): "
            "run `make capture-venv` once (it builds .venv-capture for ufg capture), or track the webcam in the "
            "browser instead: http://127.0.0.1:8000/capture.html",
            code="missing_extra",
        )
    if not args.token:
        raise UserError("an API token is needed: --token T or UFG_TOKEN", code="no_token")
    if args.video is not None and not os.path.isfile(args.video):
        raise UserError(f"--video {args.video}: no such file", code="no_video")
    argv = [python, "-m", "server.capture_client", *_capture_argv(args)]
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "UFG_TOKEN": args.token}
    env.pop("PYTHONPATH", None)  # the main venv's paths would shadow the capture venv's numpy<2
    sys.stdout.flush()
    child = subprocess.Popen(argv, env=env, start_new_session=True)
    forwarded = [0]

    def forward(signum, frame) -> None:
        forwarded[0] += 1
        if child.poll() is None:
            child.send_signal(signal.SIGINT if signum == signal.SIGINT else signal.SIGTERM)

    previous = {s: signal.signal(s, forward) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        rc = child.wait()
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
        if child.poll() is None:
            child.kill()
            child.wait()
    return rc


def _capture_argv(args: argparse.Namespace) -> list[str]:
    """``args`` back as ``server.capture_client`` options (the token travels in UFG_TOKEN, not the process list)."""
    out: list[str] = []
    if args.video is not None:
        out += ["--video", os.path.abspath(args.video)]
    elif args.camera is not None:
        out += ["--camera", str(args.camera)]
    out += ["--url", args.url, "--hand", args.hand, "--object", args.object]
    out += ["--calibration", str(args.calibration)]
    if args.handedness:
        out += ["--handedness", args.handedness]
    for flag in ("keep", "json", "preview"):
        if getattr(args, flag):
            out.append(f"--{flag}")
    out += ["--max-frames", str(args.max_frames), "--model-complexity", str(args.model_complexity)]
    if args.rate is not None:
        out += ["--rate", repr(args.rate)]
    out += ["--min-detection-confidence", repr(args.min_detection_confidence)]
    if args.focal_px is not None:
        out += ["--focal-px", repr(args.focal_px)]
    return out
