"""Request bodies of the API (pydantic), apart from the SQLAlchemy models. Units: metres, radians."""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator

from server.studio.proposals import MAX_PROPOSALS  # torch-free: imports nothing heavy

SQL_INT_MAX = 2**63 - 1  # = server.api.deps.SQL_INT_MAX (the largest integer the database stores)


class _Body(BaseModel):
    model_config = ConfigDict(extra="forbid")


class UserCreate(_Body):
    name: str = Field(min_length=1, max_length=120)
    role: Literal["admin", "reviewer", "annotator"]


class UserUpdate(_Body):
    role: Literal["admin", "reviewer", "annotator"] | None = None
    active: bool | None = None


class SessionCreate(_Body):
    hand: str = Field(min_length=1, description="hand name; '<name>_left' for the mirrored left variant")
    object: str = Field(min_length=1, description="object name")
    calibration: Annotated[int, Field(ge=0, le=SQL_INT_MAX)] | Literal["active", "default"] = Field(
        "active", description="'active' (the hand's active calibration), 'default' (0) or a version number"
    )
    handedness: Literal["right", "left"] = "right"
    mode: str = Field("webcam", max_length=32, description="webcam | replay | capture | ...")
    refine: bool = Field(False, description="per-frame fingertip refinement after JAM (docs/calibration.md)")
    fix: int | None = Field(
        None, ge=1, le=SQL_INT_MAX,
        description="a stored grasp of this hand and object (a model proposal) to correct: the session starts at its "
        "pose and each capture names it (meta.fixes)",
    )  # fmt: skip


class CaptureCreate(_Body):
    note: str = Field("", max_length=2000)


class ReviewDecision(_Body):
    version: int = Field(ge=1, le=SQL_INT_MAX, description="the grasp's row version you reviewed (a stale one gets 409)")
    note: str = Field("", max_length=5000)


class TemplateAccept(_Body):
    """Accept every pending generated grasp of one grasp template (``ufg dataset templates`` lists them)."""

    template: str = Field(min_length=1, max_length=200)
    hand: str | None = Field(None, max_length=200, description="only this hand's grasps")
    object: str | None = Field(None, max_length=200, description="only grasps on this object")
    note: str = Field("", max_length=5000)


class CalibrationCreate(_Body):
    """A calibration given directly: JAM's W blocks per finger (``human`` angle names, ``robot`` joint names, ``W``
    (r, h), ``b`` (r,)) and optionally RTJ's ``J`` (joints x actuators)."""

    blocks: dict[str, dict] = Field(
        description="finger -> {human: [...], robot: [...], W: [[...]], b: [...]}"
    )
    J: list[list[float]] | None = None
    note: str = ""
    activate: bool = False


class ExportCreate(_Body):
    hand: str
    format: Literal["parquet", "npz", "jsonl", "unifucgrasp"] = "parquet"
    category: str | None = None
    part: str | None = Field(
        None, description="only grasps with a contact on this functional part (e.g. trigger)"
    )
    lift_passed: bool | None = Field(
        None, description="only grasps whose stored lift test passed (true) or failed (false); null: any"
    )
    statuses: list[Literal["pending", "accepted", "rejected", "imported"]] = ["accepted"]
    source: Literal["human", "generated", "imported", "model"] | None = Field(
        None, description="only grasps of this origin (as `ufg export --source`); null: any"
    )
    train_ratio: float = Field(0.85, gt=0, lt=1)
    seed: int = Field(0, ge=0, le=SQL_INT_MAX)
    allow_empty: bool = False


# ------------------------------------------------------------------------------------------------ model proposals


class ProposalCreate(_Body):
    """``POST /api/proposals``: ``n`` grasps of ``hand`` on ``object`` from the active model (or ``model``)."""

    hand: str = Field(min_length=1, max_length=128, description="a hand the model was trained for")
    object: str = Field(min_length=1, max_length=128, description="object name")
    n: int = Field(8, description=f"how many grasps to propose, 1..{MAX_PROPOSALS} per request")
    model: str | None = Field(None, max_length=64, description="a stored model's name; default: the active model")
    seed: int | None = Field(None, ge=0, le=2**31 - 1, description="the latent draws' seed; default: a fresh one")
    background: bool = Field(
        False, description="checked at once, then judged in the background: 202 {id, ...}, poll GET /api/proposals/jobs/{id}"
    )
    session: int | None = Field(
        None, ge=1, le=2**31 - 1,
        description="a live session of yours: its stream gets a {\"proposals\": {...}} message as each is judged",
    )

    @field_validator("n")
    @classmethod
    def _n_in_range(cls, n: int) -> int:
        if not 1 <= n <= MAX_PROPOSALS:
            raise ValueError(
                f"n is how many grasps to propose, 1..{MAX_PROPOSALS} per request (each is executed and "
                f"lift-tested in MuJoCo), got {n}"
            )
        return n
