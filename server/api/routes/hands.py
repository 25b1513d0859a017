"""Robot hands: list, get, upload (admin; same importer, repairs and errors as ``ufg hands import``), delete."""

from __future__ import annotations

from typing import Annotated

import sqlalchemy as sa
from fastapi import APIRouter, File, Form, UploadFile
from fastapi.concurrency import run_in_threadpool

from annotation_db import queries
from annotation_db.engine import session_scope
from annotation_db.filestore import FileStore
from annotation_db.models import Hand, User
from server import robots
from server.api.deps import AdminUser, AnnotatorUser, Name, Studio
from server.api.replies import Deleted, HandDetail, HandImported, HandList
from server.api.uploads import HAND_SUFFIXES, HAND_TYPES, check_type, saved_upload
from server.errors import ConflictError, NotFoundError, UserError
from server.retarget.calibration import calibration_hand
from server.robots import import_hand, load_hand
from server.robots.store import is_bundled, remove_hand, store_dir
from server.studio.calibrations import CalibrationBook

router = APIRouter(tags=["hands"])


def hand_view(desc, calibrations: CalibrationBook, brief: bool = False) -> dict:
    """``replies.HandDetail`` (``brief``: ``replies.HandBrief``, the finger names only); the calibrations from the
    studio's database (``studio.calibrations``)."""
    cal_hand = calibration_hand(desc)
    out = {
        "name": desc.name,
        "version": desc.version,
        "handedness": desc.handedness,
        "mirrored_from": desc.mirrored_from,
        "dof": len(desc.joint_names),
        "n_actuators": len(desc.actuator_names),
        "fingers": sorted(desc.fingers),
        "active_calibration": calibrations.active_version(cal_hand),
        "description": desc.description,
    }
    if brief:
        return out
    out.update(
        joint_names=list(desc.joint_names),
        actuator_names=list(desc.actuator_names),
        limits=[[float(a), float(b)] for a, b in desc.limits],
        actuator_ranges=[[float(a), float(b)] for a, b in desc.actuator_ranges],
        fingers={
            f: {"joints": list(s.joints), "tip": s.tip, "tip_kind": s.tip_kind}
            for f, s in desc.fingers.items()
        },
        coupling=[[float(x) for x in row] for row in desc.coupling],
        calibrations=calibrations.versions(cal_hand),
        model_format=desc.model_format,
        warnings=list(desc.warnings or []),
    )
    return out


@router.get("/api/hands", response_model=HandList, response_model_exclude_unset=True)
def list_hands(studio: Studio, _: AnnotatorUser) -> dict:
    items = []
    for name in robots.list_hands():
        try:
            items.append(hand_view(load_hand(name), studio.calibrations, brief=True))
        except UserError as exc:
            items.append({"name": name, "error": str(exc)})
    return {"items": items}


@router.get("/api/hands/{name}", response_model=HandDetail, response_model_exclude_unset=True)
def get_hand(name: Name, studio: Studio, _: AnnotatorUser) -> dict:
    return hand_view(load_hand(_hand_name(name)), studio.calibrations)


def _hand_name(name: str) -> str:
    if not name or "/" in name or "\\" in name or name.startswith("."):
        raise NotFoundError(f"no hand {name!r}")
    return name


@router.post("/api/hands", status_code=201, response_model=HandImported, response_model_exclude_unset=True)
async def upload_hand(
    studio: Studio,
    file: Annotated[UploadFile, File(description="MJCF .xml, .urdf or a .zip with the model and its meshes")],
    actor: AdminUser,
    name: Annotated[str | None, Form()] = None,
    handedness: Annotated[str | None, Form()] = None,
    model: Annotated[
        str | None, Form(description="the model file inside a zip, when it holds several")
    ] = None,
    force: Annotated[bool, Form(description="replace an imported hand of the same name")] = False,
) -> dict:
    settings = studio.settings
    filename = check_type(file, HAND_TYPES, HAND_SUFFIXES)

    def work() -> dict:
        with saved_upload(file, settings.cache_dir / "uploads", filename, settings.max_upload_bytes) as path:
            result = import_hand(
                path,
                name or None,
                handedness=handedness or None,
                force=force,
                model=model or None,
                max_bytes=settings.max_upload_bytes,
                confine=True,  # an upload references only its own files
            )
        desc = result.desc
        try:
            with session_scope(studio.engine) as s:
                register_imported(s, desc, result.path, FileStore(settings.file_store), s.get(User, actor.id))
        except BaseException:
            if not force:
                remove_hand(desc.name)
            raise
        view = hand_view(desc, studio.calibrations)
        view.update(notes=result.notes, repairs=result.repairs, import_warnings=result.warnings)
        return view

    return await run_in_threadpool(work)


def register_imported(s, desc, folder, store: FileStore, actor) -> Hand:
    """Register (or update, version + 1) an imported hand with every file of its store folder."""
    existing = s.scalar(sa.select(Hand).where(Hand.name == desc.name))
    description = desc.to_dict()
    version = int(desc.version)
    if existing is not None and existing.description != description:
        version = max(version, existing.version + 1)
    files = {p.relative_to(folder).as_posix(): p for p in sorted(folder.rglob("*")) if p.is_file()}
    model = desc.model_path.relative_to(folder).as_posix() if desc.model_path.is_relative_to(folder) else None
    return queries.register_hand(
        s,
        desc.name,
        joint_names=desc.joint_names,
        actuator_names=desc.actuator_names,
        version=version,
        handedness=desc.handedness,
        description=description,
        files=files,
        model_path=model if model in files else None,
        store=store,
        actor=actor,
    )


@router.delete("/api/hands/{name}", response_model=Deleted, response_model_exclude_unset=True)
def delete_hand(name: Name, studio: Studio, actor: AdminUser) -> dict:
    """Remove an imported hand (bundled hands are read-only); refused while grasps or sessions use it."""
    name = _hand_name(name)
    if is_bundled(name) and not (store_dir() / name).exists():
        raise ConflictError(f"{name!r} is a bundled hand and cannot be removed")
    if not (store_dir() / name / "hand.toml").is_file():
        raise NotFoundError(f"no imported hand named {name!r}")
    with session_scope(studio.engine) as s:
        hand = s.scalar(sa.select(Hand).where(Hand.name == name))
        if hand is not None:
            usage = queries.library_usage(s, hand=name)
            if usage.grasps or usage.sessions:  # the hand's row goes too: nothing may reference it
                raise ConflictError(f"hand {name!r} is used by {usage.text()}: it cannot be removed")
            s.delete(hand)
            queries.audit(s, actor.id, "hand.delete", "hand", hand.id, {"name": name})
        remove_hand(name)
    return {"deleted": name}
