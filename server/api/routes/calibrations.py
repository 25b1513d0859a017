"""Calibrations of a hand (JAM's W blocks + b, RTJ's J): list, create from W/J, fit from samples, activate.

The database is where calibrations live (a row per version, one active per hand, the arrays in the file store):
these routes read and write it through the studio's ``server.studio.calibrations.CalibrationBook``
(``studio.calibrations``), as ``ufg calibrate`` does, so a version fitted on the command line is listed here with
no file import. A mirrored ``<hand>_left`` shares its source hand's calibrations.
"""

from __future__ import annotations

from datetime import UTC, datetime
from typing import Annotated, Literal

import numpy as np
from fastapi import APIRouter, File, Form, UploadFile
from fastapi.concurrency import run_in_threadpool
from pydantic import BaseModel, ConfigDict, Field

from server.api import replies
from server.api.deps import AdminUser, AnnotatorUser, CurrentUser, Name, Studio, Version
from server.api.schemas import CalibrationCreate
from server.api.uploads import SAMPLE_SUFFIXES, SAMPLE_TYPES, check_type, saved_upload
from server.errors import UserError
from server.retarget import calibration as calib
from server.retarget.auto import auto_calibrate, options_for
from server.retarget.calibration import Calibration, calibration_hand, check_calibration
from server.retarget.mapping import FingerBlock
from server.retarget.samples import read_samples
from server.robots import load_hand
from server.sim.fk import RobotFK
from server.studio.views import jsonable

router = APIRouter(tags=["calibrations"])


def calibration_view(cal) -> dict:
    d = cal.to_dict()
    d["joint_rms"] = cal.joint_rms
    return jsonable(d)


def _desc(name: str):
    if not name or "/" in name or name.startswith("."):
        raise UserError(f"bad hand name {name!r}", code="bad_name")
    return load_hand(name)


def _record(studio: Studio, cal, actor: CurrentUser, activate: bool) -> None:
    """Keep a new calibration: its row under the next free version (set on ``cal``), its arrays in the file store."""
    studio.calibrations.save(cal, actor_id=actor.id, activate=activate)


@router.get(
    "/api/hands/{name}/calibrations",
    response_model=replies.CalibrationList,
    response_model_exclude_unset=True,
)
def list_calibrations(name: Name, studio: Studio, _: AnnotatorUser) -> dict:
    hand = calibration_hand(_desc(name))
    items = [
        {
            "version": version,
            "active": active,
            "sample_count": cal.sample_count,
            "joint_rms": cal.joint_rms,
            "created_at": cal.created_at,
            "author": cal.author,
            "note": cal.note,
            "fingers": sorted(cal.blocks),
        }
        for version, active, cal in studio.calibrations.listing(hand)
    ]
    active = next((x["version"] for x in items if x["active"]), 0)
    return {"hand": hand, "active": active, "items": items}


@router.get(
    "/api/hands/{name}/calibrations/{version}",
    response_model=replies.CalibrationView,
    response_model_exclude_unset=True,
)
def get_calibration(
    name: Name, version: Version, studio: Studio, _: AnnotatorUser
) -> dict:
    return calibration_view(studio.calibrations.load(calibration_hand(_desc(name)), version))


@router.post(
    "/api/hands/{name}/calibrations",
    status_code=201,
    response_model=replies.CalibrationCreated,
    response_model_exclude_unset=True,
)
def create_calibration(
    name: Name,
    body: CalibrationCreate,
    studio: Studio,
    actor: AdminUser,
) -> dict:
    """A calibration from given W blocks (and J); checked against the hand before it is saved."""
    desc = _desc(name)
    blocks = {}
    for finger, b in body.blocks.items():
        try:
            W = np.asarray(b["W"], dtype=float)
            bias = np.asarray(b.get("b", np.zeros(len(b["robot"]))), dtype=float)
            human, robot = list(b["human"]), list(b["robot"])
        except (KeyError, TypeError, ValueError) as exc:
            raise UserError(
                f"block {finger!r}: needs human, robot, W (and b): {exc}", code="bad_block"
            ) from None
        if not (np.all(np.isfinite(W)) and np.all(np.isfinite(bias))):
            raise UserError(f"block {finger!r}: W and b must be finite", code="nan")
        blocks[finger] = FingerBlock(human, robot, W, bias)
    J = None if body.J is None else np.asarray(body.J, dtype=float)
    if J is not None and not np.all(np.isfinite(J)):
        raise UserError("J must be finite", code="nan")
    cal = Calibration(
        hand=calibration_hand(desc),
        blocks=blocks,
        J=J,
        hand_version=int(desc.version),
        handedness=desc.handedness,
        joint_names=list(desc.joint_names),
        actuator_names=list(desc.actuator_names),
        author=actor.name,
        note=body.note,
        created_at=datetime.now(UTC).isoformat(timespec="seconds"),
    )
    warnings = check_calibration(cal, desc)
    _record(studio, cal, actor, body.activate)
    return {**calibration_view(cal), "active": body.activate, "warnings": warnings}


@router.post(
    "/api/hands/{name}/calibrations/fit",
    status_code=201,
    response_model=replies.CalibrationFitted,
    response_model_exclude_unset=True,
)
async def fit_calibration(
    name: Name,
    studio: Studio,
    samples: Annotated[UploadFile, File(description="paired samples, JSON or CSV (docs/calibration.md)")],
    actor: AdminUser,
    fingertips: Annotated[bool, Form(description="add the fingertip-alignment term (MuJoCo FK)")] = False,
    activate: Annotated[bool, Form()] = False,
    note: Annotated[str, Form()] = "",
) -> dict:
    """Fit W from uploaded paired samples; returns the calibration with its per-finger residuals."""
    settings = studio.settings
    filename = check_type(samples, SAMPLE_TYPES, SAMPLE_SUFFIXES)

    def work() -> dict:
        desc = _desc(name)
        with saved_upload(
            samples, settings.cache_dir / "uploads", filename, settings.max_upload_bytes
        ) as path:
            data = read_samples(path)
        tip_fk = tip_jac = None
        try:
            fk = RobotFK(desc)
            tip_fk, tip_jac = fk.tip_fk, fk.tip_fk_jac
        except UserError:
            if fingertips:
                raise
        cal = calib.fit_calibration(
            desc, data, fingertips=fingertips, tip_fk=tip_fk, tip_jac=tip_jac, author=actor.name, note=note
        )
        _record(studio, cal, actor, activate)
        return {**calibration_view(cal), "active": activate}

    return await run_in_threadpool(work)


class AutoCalibrationRequest(BaseModel):
    """``POST /api/hands/{name}/calibrations/auto``: the model's postures, plus an optional recording
    ``keypoints`` ``(T, 21, 3)`` metres whose training split joins them (its held-out split is measured)."""

    model_config = ConfigDict(extra="forbid")
    seed: int = Field(0, ge=0, le=2**31 - 1)
    heldout: float = Field(0.3, ge=0.0, lt=1.0)
    max_frames: int | None = Field(None, ge=1)
    handedness: Literal["right", "left"] = "right"
    keypoints: list[list[list[float]]] | None = None
    activate: bool = False
    note: str = Field("", max_length=2000)


@router.post(
    "/api/hands/{name}/calibrations/auto",
    status_code=201,
    response_model=replies.CalibrationAuto,
    response_model_exclude_unset=True,
)
def auto_calibration(
    name: str,
    body: AutoCalibrationRequest,
    studio: Studio,
    actor: AdminUser,
) -> dict:
    """Fit W from fingertip geometry, no person needed (``ufg calibrate auto``); stored like a recorded
    calibration, with the per-finger residuals and the held-out fidelity report."""
    desc = _desc(name)
    kp = None
    if body.keypoints is not None:
        kp = np.asarray(body.keypoints, dtype=float) if body.keypoints else np.zeros((0, 21, 3))
        if kp.ndim != 3 or kp.shape[1:] != (21, 3) or kp.shape[0] < 2:
            raise UserError(f"keypoints must be (T >= 2, 21, 3) metres, got shape {kp.shape}", code="shape")
    options = options_for(desc.name, {"seed": body.seed, "heldout": body.heldout, "max_frames": body.max_frames})
    cal, report = auto_calibrate(desc, RobotFK(desc), kp, body.handedness, options, author=actor.name,
                                 note=body.note)
    _record(studio, cal, actor, body.activate)
    return {**calibration_view(cal), "active": body.activate, "report": jsonable(report.to_dict())}


@router.post(
    "/api/hands/{name}/calibrations/{version}/activate",
    response_model=replies.CalibrationActivated,
    response_model_exclude_unset=True,
)
def activate(
    name: Name,
    version: Version,
    studio: Studio,
    actor: AdminUser,
) -> dict:
    """Make ``version`` the hand's active calibration (0 = back to the description's mapping). New sessions use it."""
    hand = calibration_hand(_desc(name))
    studio.calibrations.activate(hand, version, actor_id=actor.id)
    return {"hand": hand, "active": version}
