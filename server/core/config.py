"""Settings from the environment (``UFG_*``), one place for every path and URL.

All mutable state lives under ``UFG_DATA_DIR`` (default ``./data``): the SQLite file, the hand and object stores,
the content-addressed file store and exports. Bundled assets (``assets/``) are read-only.
"""

from __future__ import annotations

import socket
from functools import lru_cache
from pathlib import Path

from pydantic import Field, ValidationError
from pydantic_settings import BaseSettings, SettingsConfigDict

from server.core.lift_params import LiftParams
from server.errors import UserError

REPO_ROOT = Path(__file__).resolve().parents[2]
ASSETS_DIR = REPO_ROOT / "assets"


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="UFG_", extra="ignore")

    data_dir: Path = Path("./data")
    database_url: str | None = None
    shared_data: Path = REPO_ROOT.parent / "shared" / "data"
    host: str = "127.0.0.1"
    port: int = 8000
    viewer_port: int = 8080
    max_upload_bytes: int = 200 * 1024 * 1024
    viewer: bool = True  # start the viser viewer with `ufg serve` (UFG_VIEWER=0 turns it off)
    max_sessions: int = 64  # live annotation sessions one server runs at once (admins are never refused by it)
    # live sessions one user may run at once, so one annotator cannot fill max_sessions for everyone (0 = no limit)
    max_sessions_per_user: int = Field(16, ge=0)
    # a lone stream's frames run in the event loop thread (two thread hand-offs fewer per frame); with several
    # streams they go to the shared frame pool (UFG_STREAM_INLINE=0: always the pool)
    stream_inline: bool = True
    # seconds between checks of the object.toml of the imported objects live sessions use: a `ufg objects part`
    # edit (another process) reaches those sessions within this time (server/studio/parts_watch.py; 0 = off)
    parts_watch_s: float = Field(2.0, ge=0.0)
    # minutes a live session may go without a stream, a frame or a capture before the server closes it (a tab closed
    # without Stop would otherwise hold its MuJoCo scene and a place of max_sessions for good; 0 = never)
    session_idle_min: float = Field(120.0, ge=0.0)
    # the URLs browsers reach the studio at, when they are not http://<host>:<port> (a reverse proxy, TLS, docker):
    # the viewer's link to the webcam page and the pages' link to the viewer use them
    public_url: str | None = None
    viewer_public_url: str | None = None
    # periodic backups by `ufg serve` (server/studio/backup_schedule.py): off unless UFG_BACKUP_DIR is set
    backup_dir: Path | None = None
    backup_interval_h: float = 24.0
    backup_keep: int = 7
    # the lift test a capture runs (server/sim/lift.py; DexGraspBench's criteria by default): the palm rises
    # lift_height_m over lift_duration_s, holds lift_hold_s; the grasp passes when the object moved less than
    # lift_max_translation_m and turned less than lift_max_rotation_deg relative to the palm. Each stored grasp
    # keeps the parameters it was judged with; `ufg sim grasp` / `ufg sim lift` use these too
    lift_height_m: float = Field(0.10, ge=0.0, le=1.0)
    lift_duration_s: float = Field(1.0, gt=0.0, le=10.0)
    lift_hold_s: float = Field(1.0, gt=0.0, le=10.0)
    lift_max_translation_m: float = Field(0.05, gt=0.0, le=1.0)
    lift_max_rotation_deg: float = Field(15.0, gt=0.0, le=180.0)
    # seconds the object settles into the grasp (weight cancelled, annotation weld off) before the lift; 0 = lift
    # straight from the captured state (LiftParams.settle_s)
    lift_settle_s: float = Field(0.0, ge=0.0, le=5.0)
    # the disturbance test a capture's lift worker runs after a passing lift test (server/sim/disturb.py, the
    # dataset generator's): pushes of this many times the object's weight from six directions, 0.5 s each, the
    # grasp holding when the object moved < 2 cm and turned < 10 deg relative to the palm; 0 = not run
    capture_disturbance: float = Field(1.0, ge=0.0, le=20.0)
    # where a capture's lift test runs (server/studio/lifts.py): in this many worker processes, off the process that
    # serves the streams (the capture is acknowledged first, its verdict follows on the stream and in GET
    # /api/grasps/{id}); 0 = inline in the capture request, before its commit (for debugging: it stalls every
    # live stream while it runs). The workers run at this much lower CPU priority than the streams (nice), and a
    # shutdown waits this long for the verdicts still pending before it marks them error
    lift_workers: int = Field(1, ge=0, le=32)
    # the server process's GIL switch interval (ms; Python's default is 5): a frame thread that released the GIL
    # (in mj_step) waits up to this long to get it back from a thread running Python (a capture's or a review's
    # database and JSON work), once per release. bench/team_load.py's "GIL" case: one stream's frames beside a
    # 10 ms burst of Python every 60 ms, p99 ~11 ms at 5 ms, ~6-8 ms at 0.5 ms; alone, about the same either way
    gil_switch_ms: float = Field(0.5, ge=0.05, le=100.0)
    lift_worker_nice: int = Field(5, ge=0, le=19)
    # freeze the objects the server holds once it has started (gc.freeze: modules, the studio's state, the warmed
    # scenes) out of the garbage collector's reach: a full collection then walks only what came after, not the
    # ~230k startup objects, which took ~40-140 ms of GIL (measured at load 3-24) and stalled every live stream's
    # frames that long, most often beside a proposal run's or an export's allocations (bench/proposals.py)
    gc_freeze: bool = True
    # where live sessions' pipelines run (server/studio/session_workers.py): in this many worker processes (frames
    # and results cross a pipe; the viewer and captures read each frame's state snapshot), sessions placed on the
    # least loaded one, a dead one's sessions rebuilt on another from their last frame; 0 = in the server process,
    # on its frame threads (the default for now: see docs/deployment.md for why and when to turn it on)
    session_workers: int = Field(0, ge=0, le=64)
    # with session workers: the server process counts as one more slot, holding at most this many live sessions
    # (its frames run there, inline in the event loop when alone: the in-process speed); 0 = every session in a worker
    session_workers_here: int = Field(0, ge=0, le=64)
    lift_drain_s: float = Field(10.0, ge=0.0, le=300.0)

    def capture_disturbance_params(self) -> dict[str, float] | None:
        """The disturbance test captures run (``server.sim.disturb.DisturbParams`` fields), None when it is off."""
        return None if self.capture_disturbance <= 0 else {"force_x_weight": float(self.capture_disturbance)}

    def lift_params(self) -> LiftParams:
        """The lift test these settings ask for (the scene's timestep); ``server.sim.lift`` runs it."""
        return LiftParams(
            height_m=self.lift_height_m,
            lift_duration_s=self.lift_duration_s,
            hold_duration_s=self.lift_hold_s,
            max_translation_m=self.lift_max_translation_m,
            max_rotation_deg=self.lift_max_rotation_deg,
            settle_s=self.lift_settle_s,
        )

    @property
    def resolved_data_dir(self) -> Path:
        return self.data_dir.expanduser().resolve()

    @property
    def db_url(self) -> str:
        if self.database_url:
            return self.database_url
        return f"sqlite:///{self.resolved_data_dir / 'ufg.sqlite3'}"

    @property
    def browser_host(self) -> str:
        """The host name a browser can use for this server: ``host``, or this machine's name when the server
        listens on every interface (``0.0.0.0`` / ``::`` are not addresses a browser elsewhere can open)."""
        if self.host in ("0.0.0.0", "::", ""):
            return socket.gethostname() or "localhost"  # no DNS lookup (getfqdn can stall a start)
        return self.host

    @property
    def api_public_url(self) -> str:
        """The API's and pages' URL as browsers reach it: ``UFG_PUBLIC_URL``, else ``http://<browser_host>:<port>``."""
        return (self.public_url or f"http://{self.browser_host}:{self.port}").rstrip("/")

    def viewer_url_for(self, port: int) -> str:
        """The viewer's URL as browsers reach it: ``UFG_VIEWER_PUBLIC_URL``, else ``http://<browser_host>:<port>``
        (``port``: the one viser actually took). The pages prefer their own host name with ``GET /api/health``'s
        ``viewer_port`` unless the public URL is set (``viewer_public``)."""
        return (self.viewer_public_url or f"http://{self.browser_host}:{port}").rstrip("/")

    @property
    def hand_store(self) -> Path:
        return self.resolved_data_dir / "hands"

    @property
    def object_store(self) -> Path:
        return self.resolved_data_dir / "objects"

    @property
    def file_store(self) -> Path:
        return self.resolved_data_dir / "files"

    @property
    def export_dir(self) -> Path:
        return self.resolved_data_dir / "exports"

    @property
    def calibration_store(self) -> Path:
        return self.resolved_data_dir / "calibrations"

    @property
    def cache_dir(self) -> Path:
        return self.resolved_data_dir / "cache"


class SettingsError(UserError):
    """A ``UFG_*`` environment variable (or ``.env`` entry) that does not parse: the message names it."""

    code = "bad_setting"


def load_settings() -> Settings:
    """``Settings()`` from the environment; a value that does not parse is a :class:`SettingsError` naming the
    variable (``ufg`` prints it and exits 2) instead of pydantic's traceback."""
    try:
        return Settings()
    except ValidationError as exc:
        problems = []
        for err in exc.errors():
            field = ".".join(str(part) for part in err.get("loc", ())) or "?"
            got = err.get("input")
            problems.append(f"UFG_{field.upper()}={got!r}: {err.get('msg', 'invalid')}")
        raise SettingsError("bad setting " + "; ".join(problems)) from None


@lru_cache(maxsize=1)
def _cached() -> Settings:
    return load_settings()


def get_settings(fresh: bool = False) -> Settings:
    """The process settings. ``fresh=True`` re-reads the environment (tests that change ``UFG_*``)."""
    if fresh:
        _cached.cache_clear()
    return _cached()
