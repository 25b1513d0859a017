"""Reply models of the API (pydantic): what every JSON route answers, so ``/docs`` and ``/openapi.json`` show each
reply's schema and a client can be generated from it. Request bodies are in :mod:`server.api.schemas`.

The routes still build their replies as dicts (:mod:`server.studio.views`, the route modules); these models *describe*
those dicts. Each route declares ``response_model=`` with ``response_model_exclude_unset=True``, so a key a view
leaves out (``last_frame`` before a session's first frame, ``files`` of an export not done yet) stays out of the
reply instead of coming back as ``null``.

A reply model forbids keys it does not name (:class:`Reply`, ``extra="forbid"``): a key a view emits that is missing
here makes the reply fail validation (a 500 the tests see at once), where a model that ignored it would silently drop
it from the reply. Open-ended on purpose (``extra="allow"``, :class:`OpenReply`): only :class:`ModelInfo`, a stored
model's whole ``model.json`` (its config and manifests grow with ``server.learn``). Free-form *fields* (a grasp's
``meta``, an export's ``params``, the auto-calibration ``report``) are typed ``dict[str, Any]`` inside otherwise closed
models.

Units as everywhere in the API: metres, radians, seconds, newtons; quaternions ``wxyz``; times ISO 8601 UTC strings
(proposal jobs: epoch seconds). A float that is not finite is sent as ``null`` (:func:`server.studio.views.jsonable`).
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field


class Reply(BaseModel):
    """A closed reply: exactly the keys named (an unnamed key fails validation instead of vanishing)."""

    model_config = ConfigDict(extra="forbid")


class OpenReply(BaseModel):
    """An open-ended reply: the named keys and whatever else the stored document holds."""

    model_config = ConfigDict(extra="allow")


class ListError(Reply):
    """A library entry (hand or object) whose description cannot be read: listed with why, not silently missing."""

    name: str
    error: str


class Deleted(Reply):
    deleted: str = Field(description="the removed hand's or object's name")


# ------------------------------------------------------------------------------------------------------- health


class DatabaseStatus(Reply):
    status: str = Field(description="'ok' or 'error: <type>'")
    revision: str | None = Field(description="the migration the database is at")
    backend: str = Field(description="sqlite, postgresql, ...")


class BackupSchedule(Reply):
    """The periodic backups (``UFG_BACKUP_DIR``); only ``enabled`` (false) when they are off."""

    enabled: bool
    every_h: float | None = None
    keep: int | None = None
    last: str | None = Field(None, description="created_at of the newest complete backup")
    last_ok: bool | None = Field(None, description="whether the last attempt worked (null: none yet)")
    next: str | None = None
    running: bool | None = None


class LiftParamsView(Reply):
    """``server.sim.lift.LiftParams``: the lift test a capture runs (``UFG_LIFT_*``)."""

    height_m: float
    lift_duration_s: float
    hold_duration_s: float
    max_translation_m: float
    max_rotation_deg: float
    timestep: float | None = Field(description="null: the scene's own")
    control_every: int
    settle_s: float
    stop_when_fallen: bool


class LiftWorkers(Reply):
    workers: int = Field(description="lift worker processes (UFG_LIFT_WORKERS; 0 = inline)")
    pending: int = Field(description="verdicts still to come")
    restarts: int = Field(description="pools replaced after a worker died")


class WorkerSlot(Reply):
    slot: int
    pid: int
    ready: bool = Field(description="started and serving")
    sessions: int = Field(description="live sessions it runs")


class SessionWorkers(Reply):
    """Where live sessions' pipelines run (``UFG_SESSION_WORKERS``; 0 = all in the server process)."""

    workers: int = Field(description="session worker processes (UFG_SESSION_WORKERS)")
    in_server: int = Field(0, description="live sessions run in the server process itself")
    in_server_limit: int = Field(0, description="the most it takes (UFG_SESSION_WORKERS_HERE)")
    per_worker: list[WorkerSlot] = Field(default_factory=list)
    restarts: int = Field(0, description="workers started again after one died")
    rebuilt: int = Field(0, description="sessions rebuilt on another worker after theirs died")
    reader: str | None = Field(None, description="what reads the workers' results: 'event loop' or 'threads'")


class Health(Reply):
    status: Literal["ok", "degraded"]
    version: str
    database: DatabaseStatus
    live_sessions: int
    viewer_url: str | None
    viewer_port: int | None
    viewer_public: bool = Field(description="UFG_VIEWER_PUBLIC_URL is set")
    backups: BackupSchedule
    lift_test: LiftParamsView
    lift_workers: LiftWorkers
    session_workers: SessionWorkers


# -------------------------------------------------------------------------------------------------------- users


class Me(Reply):
    id: int
    name: str
    role: str


class ViewerCode(Reply):
    code: str = Field(description="one use, signs the 3-D viewer in as this user")
    expires_in_s: float
    user: str
    viewer_url: str | None


class UserView(Reply):
    id: int
    name: str
    role: Literal["admin", "reviewer", "annotator"]
    active: bool
    created_at: str


class UserList(Reply):
    items: list[UserView]


class UserCreated(UserView):
    token: str = Field(description="the new user's API token, shown this once")


class TokenView(Reply):
    id: int
    label: str | None
    created_at: str
    revoked_at: str | None


class UserDetail(UserView):
    tokens: list[TokenView]


class TokenIssued(Reply):
    name: str
    token: str = Field(description="shown this once")
    revoked: int = Field(description="old tokens revoked first (?revoke_others=true)")


class TokensRevoked(Reply):
    name: str
    revoked: int


# -------------------------------------------------------------------------------------------------------- hands


class HandBrief(Reply):
    name: str
    version: int
    handedness: str
    mirrored_from: str | None = Field(description="the right hand a '<name>_left' variant mirrors")
    dof: int
    n_actuators: int
    fingers: list[str]
    active_calibration: int = Field(description="0: the description's own mapping")
    description: str


class HandList(Reply):
    items: list[HandBrief | ListError]


class FingerView(Reply):
    joints: list[str] = Field(description="proximal -> distal")
    tip: str
    tip_kind: str = Field(description="site or body")


class HandDetail(HandBrief):
    fingers: dict[str, FingerView]  # type: ignore[assignment]  # the brief view lists the names only
    joint_names: list[str]
    actuator_names: list[str]
    limits: list[list[float]] = Field(description="per joint [lo, hi], rad")
    actuator_ranges: list[list[float]]
    coupling: list[list[float]] = Field(description="RTJ's J: joints x actuators")
    calibrations: list[int] = Field(description="saved calibration versions, ascending")
    model_format: str = Field(description="mjcf or urdf")
    warnings: list[str]


class HandImported(HandDetail):
    notes: list[str]
    repairs: list[str]
    import_warnings: list[str]


# ------------------------------------------------------------------------------------------------- calibrations


class CalibrationItem(Reply):
    version: int
    active: bool
    sample_count: int
    joint_rms: float | None = Field(description="rad")
    created_at: str
    author: str
    note: str
    fingers: list[str]


class CalibrationList(Reply):
    hand: str = Field(
        description="the hand whose calibrations these are (a '<name>_left' shares its source's)"
    )
    active: int
    items: list[CalibrationItem]


class CalibrationFit(Reply):
    fingertips: bool
    weight: float
    regularization: float
    tip_scale: float | None
    auto: dict[str, Any] | None = Field(
        None, description="the AutoOptions an auto-calibration ran with (server.retarget.auto.options_for); null: recorded"
    )


class MappingBlockView(Reply):
    """JAM's W block of one finger: ``robot = W @ human + b``."""

    human: list[str]
    robot: list[str]
    W: list[list[float]]
    b: list[float]


class FingerFitView(Reply):
    """``server.retarget.calibration.FingerFit``: how well one finger's block fits (rad, mm)."""

    samples: int
    joint_rms: float | None
    joint_max: float | None
    fingertip_mm: float | None = None
    fingertip_max_mm: float | None = None
    limits_active: bool = False


class CalibrationView(Reply):
    """A calibration (``server.retarget.calibration.Calibration.to_dict``) with its overall ``joint_rms``."""

    format: str
    hand: str
    version: int
    hand_version: int | None
    handedness: str
    created_at: str
    author: str
    note: str
    sample_count: int
    fit: CalibrationFit
    units: dict[str, str]
    joint_names: list[str]
    actuator_names: list[str]
    blocks: dict[str, MappingBlockView]
    J: list[list[float]] | None = Field(description="RTJ's J (joints x actuators); null: the hand's own")
    residuals: dict[str, FingerFitView]
    joint_rms: float | None


class CalibrationFitted(CalibrationView):
    active: bool = Field(description="whether it was made the active calibration")


class CalibrationCreated(CalibrationFitted):
    warnings: list[str]


class CalibrationAuto(CalibrationFitted):
    report: dict[str, Any] = Field(
        description="server.retarget.auto.AutoReport: postures solved, thumb reach, held-out fidelity before and after"
    )


class CalibrationActivated(Reply):
    hand: str
    active: int


# ------------------------------------------------------------------------------------------------------ objects


class ObjectBrief(Reply):
    name: str
    category: str
    scale: float = Field(description="metres per mesh-file unit")
    mass: float = Field(description="kg")
    radius: float = Field(description="m")
    bounds: list[list[float]] = Field(description="[[min x, y, z], [max x, y, z]] m, object frame")
    bundled: bool
    version: int
    description: str
    mesh_url: str
    part_names: list[str]


class ObjectPage(Reply):
    items: list[ObjectBrief | ListError]
    total: int
    offset: int
    limit: int
    next_offset: int | None = Field(description="the next page's offset; null on the last page")


class PartView(Reply):
    """A functional part: an axis-aligned box in the object frame (m)."""

    center: list[float]
    half_extents: list[float]
    kind: str
    description: str


class ObjectDetail(ObjectBrief):
    com: list[float]
    inertia: list[list[float]] = Field(description="kg m^2 about the centre of mass")
    functional_parts: dict[str, PartView]
    collision_parts: list[str] = Field(description="download URLs of the convex collision parts")
    mass_source: str
    notes: list[str]
    units: dict[str, str]


class ObjectPartsEdited(ObjectDetail):
    live_sessions_updated: int = Field(description="live sessions on the object that use the new parts now")


# ----------------------------------------------------------------------------------------------------- sessions


class LastFrame(Reply):
    seq: int
    force_closure: bool
    epsilon: float | None
    n_contacts: int


class LiveSession(Reply):
    """A live session (``server.studio.views.live_session_view``); ``started_at`` / ``ended_at`` from its row in
    ``GET /api/sessions/{id}``, ``last_frame`` once a frame was accepted."""

    id: int
    owner: str
    owner_id: int
    hand: str
    object: str
    calibration_version: int
    handedness: str
    live: bool
    streaming: bool
    idle_s: float = Field(description="seconds since the last frame, capture or stream (0 while streaming)")
    frames_processed: int
    frames_dropped: int
    stream_url: str
    fixes: int | None = Field(description="the stored grasp this session corrects (POST with fix)")
    last_frame: LastFrame | None = None
    started_at: str | None = None
    ended_at: str | None = None


class SessionRecord(Reply):
    """A session that is no longer live: its row."""

    id: int
    live: Literal[False]
    owner_id: int
    started_at: str
    ended_at: str | None
    mode: str


class LiveSessionList(Reply):
    items: list[LiveSession]


class SessionClosed(Reply):
    id: int
    live: Literal[False]
    ended_at: str


# ------------------------------------------------------------------------------------------------------- grasps

LiftState = Literal["pending", "done", "error", "none"]


class GraspSummary(Reply):
    """The list view of a grasp (no arrays)."""

    id: int
    hand: str
    object: str
    category: str | None
    session_id: int | None
    status: str = Field(description="pending, accepted, rejected, imported")
    version: int = Field(description="the row version a review names (a stale one is 409)")
    source: str
    force_closure: bool | None
    epsilon: float | None
    penetration: float | None = Field(description="m")
    lift_passed: bool | None
    lift_state: LiftState
    annotator: str | None
    reviewer: str | None
    created_at: str
    reviewed_at: str | None


class GraspPage(Reply):
    items: list[GraspSummary]
    total: int
    offset: int
    limit: int
    next_offset: int | None = Field(description="the next page's offset; null on the last page")


class CaptureList(Reply):
    items: list[GraspSummary]
    total: int


class LiftCounts(Reply):
    passed: int
    failed: int
    not_run: int


class GraspStats(Reply):
    """``annotation_db.queries.grasp_counts`` and ``proposal_counts`` (``by_model``)."""

    total: int
    by_status: dict[str, int]
    by_hand: dict[str, int]
    by_category: dict[str | None, int]
    by_annotator: dict[str, dict[str, int]]
    accepted_lift_failed: int
    lift_by_hand: dict[str, LiftCounts]
    lift_by_annotator: dict[str, LiftCounts]
    by_source: dict[str, dict[str, int]] = Field(
        description="human | generated | imported | model -> status -> n"
    )
    by_model: dict[str, dict[str, float | None]] = Field(
        description="model -> {status: n, ..., median_decision_s (null while none is reviewed)}"
    )


class ReviewView(Reply):
    id: int
    decision: Literal["accept", "reject"]
    note: str
    grasp_version: int
    reviewer_id: int | None
    reviewer: str | None
    created_at: str


Vector = list[float]
Matrix = list[list[float]]


class GraspDetail(Reply):
    """Every stored field of a grasp, under ``server.grasp.record.GraspRecord``'s names (metres, radians; the
    contacts in the record's frame), plus its ``category``, ``lift_state`` / ``lift_error`` and its ``reviews``."""

    id: int
    hand: str
    hand_version: int
    calibration_version: int
    object_name: str
    object_id: int | None
    object_scale: float
    pose_frame: str
    base_pos: Vector = Field(description="palm position (m)")
    base_quat_wxyz: Vector
    joint_names: list[str]
    joint_values: Vector = Field(description="rad")
    actuator_names: list[str]
    actuator_values: Vector = Field(description="RTJ's actuator targets u")
    handedness: str | None
    human_keypoints: Matrix | None = Field(description="the 21 x 3 keypoints (m) of the captured frame")
    human_angles: Vector | None = Field(description="K2J's angles (rad) of that frame")
    human_angle_names: list[str]
    contact_positions: Matrix
    contact_normals: Matrix
    contact_normal_forces: Vector
    contact_tangent_forces: Matrix
    contact_penetrations: Vector
    contact_bodies: list[str]
    contact_fingers: list[str]
    contact_parts: list[str]
    force_closure: bool | None
    epsilon: float | None
    torque_length: float | None
    mu: float
    rays: int
    penetration: float | None
    lift_passed: bool | None
    lift_translation_m: float | None
    lift_rotation_deg: float | None
    lift_params: dict[str, Any] = Field(
        description="the LiftParams the grasp was judged with ({} when never)"
    )
    annotator: str | None
    reviewer: str | None
    status: str
    review_note: str
    source: str
    meta: dict[str, Any] = Field(
        description="free-form: seq, note, lift_reason, functional, fixes, proposal, ..."
    )
    version: int
    created_at: str | None
    updated_at: str | None
    reviewed_at: str | None
    session_id: int | None
    source_ref: str | None
    quality_params: dict[str, Any]
    category: str | None
    lift_state: LiftState
    lift_error: str
    reviews: list[ReviewView]


class TemplateAccepted(Reply):
    template: str
    accepted: int
    ids: list[int]


class TemplateRate(Reply):
    tried: int
    validated: int
    rate: float | None


class HandDiversity(Reply):
    grasps: int
    joints: list[str]
    entropy_bits: list[float]
    mean_entropy_bits: float
    pca_std_rad: list[float]


class DatasetStats(Reply):
    """``server.dataset.stats.collect`` (``ufg dataset stats --json``): what the dashboard's dataset panel draws."""

    grasps: int
    by: dict[str, dict[str, int]] = Field(
        description="category | hand | source | status | category_hand ('mug/inspire') -> n"
    )
    functional_hit_rate: float | None
    pass_rate_per_template: dict[str, TemplateRate] = Field(
        description="from the generator's run log: tried, validated and their ratio per template"
    )
    disturbance_by_hand: dict[str, LiftCounts] = Field(
        description="the optional disturbance test: passed, failed, not_run per hand"
    )
    diversity: dict[str, HandDiversity]


# ------------------------------------------------------------------------------------------ models and proposals


class ModelSummary(Reply):
    """``server.learn.store.model_summary``: what ``GET /api/models`` lists of a stored CVAE."""

    name: str
    active: bool
    preset: str | None
    conditioning: Any
    hands: list[str]
    params: int | None
    steps: int | None
    train_time_s: float | None
    metrics: dict[str, Any] = Field(description="the last steps' losses")
    data: list[dict[str, Any]] = Field(
        description="the exports it was trained on (hand, manifest_sha256, splits)"
    )
    weights_sha256: str | None
    code_version: str | None
    created: str | None


class ModelList(Reply):
    active: str | None
    torch: bool = Field(description="whether this server can sample from the models")
    items: list[ModelSummary]


class ModelInfo(OpenReply):
    """A stored model's whole ``model.json`` (config, hands with joint names and limits, data manifests, metrics),
    plus ``active``. Open-ended: ``server.learn`` owns that document and adds to it."""

    active: bool
    name: str | None = None
    config: dict[str, Any] | None = Field(None, description="the training config (preset, sizes, conditioning)")
    hands: dict[str, Any] | None = Field(None, description="hand -> {joint_names, limits, version}")
    params: int | None = None
    data: list[dict[str, Any]] | None = Field(None, description="the exports it was trained on")
    metrics: dict[str, Any] | None = None
    weights_sha256: str | None = None
    created: str | None = None


class Verdict(Reply):
    """One grasp judged in MuJoCo: ``server.sim.verdict.Verdict.to_dict()`` (its fields but the record; a test
    holds the two together)."""

    force_closure: bool
    epsilon: float
    penetration_m: float
    lift_passed: bool
    lift_translation_m: float
    lift_rotation_deg: float
    contacts: int
    fingers: list[str]
    parts: list[str] = Field(description="the object's functional parts touched")
    start_penetration_m: float = Field(
        0.0,
        description="how deep the hand started inside the object (executed from its joints; > 5 mm fails)",
    )


class JudgedProposal(Verdict):
    """One judged proposal as soon as it is judged (a background job's ``items``: unranked, not stored yet): its
    :class:`Verdict`, then ``base_pos`` / ``base_quat_wxyz`` / ``joint_values``: the palm pose (object frame, m) and
    joints (rad) of the judged MuJoCo state, the record's; ``proposed``: what the model said before the hand closed
    on the object."""

    index: int
    latent: list[float] = Field(description="the CVAE's latent z of this draw")
    base_pos: list[float]
    base_quat_wxyz: list[float]
    joint_names: list[str]
    joint_values: list[float]
    proposed: dict[str, list[float]]


class ProposalItem(JudgedProposal):
    """One judged proposal, ranked and stored as a pending grasp (``grasp_id``)."""

    grasp_id: int
    rank: int


class ProposalReply(Reply):
    """The ranked proposals (held first, then force closure, then epsilon), all stored as pending grasps."""

    model: str
    weights_sha256: str
    seed: int
    hand: str
    object: str
    n: int
    held: int
    sample_s: float
    judge_s: float
    items: list[ProposalItem]


class JobError(Reply):
    code: str
    message: str
    status: int = Field(description="the HTTP status the error would have had")


class ProposalJob(Reply):
    """A background proposal run (``server.studio.proposal_jobs``)."""

    id: int
    status: Literal["running", "done", "failed"]
    judged: int
    n: int
    items: list[JudgedProposal] = Field(
        description="the proposals judged so far, in the order judged, each as soon as it is (from the since-th)"
    )
    since: int = Field(0, description="how many judged items this reply skips (the ?since= asked for)")
    reply: ProposalReply | None = Field(description="the 201's body, once done")
    error: JobError | None
    started_at: float = Field(description="epoch seconds")
    finished_at: float | None


# ------------------------------------------------------------------------------------------------------ exports


class ExportJob(Reply):
    """An export job (``server.studio.views.job_view``); ``files`` and ``download_url`` once it is done."""

    id: int
    status: str = Field(description="queued, running, done, failed")
    progress: float = Field(description="0..1")
    rows_done: int
    rows_total: int | None
    params: dict[str, Any] = Field(description="the export's query (hand, format, filters, split)")
    manifest_sha256: str | None
    error: str | None
    created_at: str
    started_at: str | None
    finished_at: str | None
    files: list[str] | None = Field(None, description="paths inside the export, once done")
    download_url: str | None = Field(None, description="all files as one zip, once done")


class ExportCreated(ExportJob):
    url: str = Field(description="poll it")


class ExportList(Reply):
    items: list[ExportJob]


# ------------------------------------------------------------------------------------------------------ backups


class BackupItem(Reply):
    name: str
    created_at: str | None
    grasps: dict[str, Any] = Field(description="grasp counts in the backup")
    grasps_total: int
    schema_revision: str | None = Field(alias="schema", description="the database migration it holds")
    store_files: int
    store_bytes: int
    linked_files: int


class BackupList(Reply):
    schedule: BackupSchedule
    items: list[BackupItem]


class BackupStarted(Reply):
    started: bool
    schedule: BackupSchedule


# ------------------------------------------------------------------------------------------------------- files


def binary(media_type: str, description: str) -> dict[int | str, dict[str, Any]]:
    """``responses=`` of a route that answers a file: its 200 is ``media_type`` bytes, not JSON."""
    schema = {"type": "string", "format": "binary"}
    return {200: {"description": description, "content": {media_type: {"schema": schema}}}}
