"""Objects: list, get (with its meshes to download), upload (admin: a mesh or MJCF + category), functional parts
(admin: set or remove one part of an imported object; live sessions on it use the new parts at once)."""

from __future__ import annotations

import mimetypes
import threading
from typing import Annotated

import sqlalchemy as sa
from fastapi import APIRouter, File, Form, Query, UploadFile
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import FileResponse
from pydantic import BaseModel, Field

from annotation_db import queries
from annotation_db.engine import session_scope
from annotation_db.filestore import FileStore
from annotation_db.models import GraspObject, User
from server import objects as library
from server.api.deps import (
    AdminUser,
    AnnotatorUser,
    CurrentUser,
    Index,
    Name,
    Offset,
    Studio,
)
from server.api.replies import Deleted, ObjectDetail, ObjectPage, ObjectPartsEdited, binary
from server.api.uploads import OBJECT_SUFFIXES, OBJECT_TYPES, check_type, saved_upload
from server.errors import ConflictError, NotFoundError, UserError
from server.objects import import_object, load_object, make_part, parse_part_specs, remove_object, set_parts
from server.objects.description import PART_SPEC_HELP
from server.objects.orientation import parse_up_axis

router = APIRouter(tags=["objects"])
_MESH = binary("application/octet-stream", "the mesh file, in its own type (model/obj, model/stl, ...)")


def object_view(desc, brief: bool = False) -> dict:
    """``replies.ObjectDetail`` (``brief``: ``replies.ObjectBrief``)."""
    out = {
        "name": desc.name,
        "category": desc.category,
        "scale": float(desc.scale),
        "mass": float(desc.mass),
        "radius": float(desc.radius),
        "bounds": [[float(x) for x in row] for row in desc.bounds],
        "bundled": bool(desc.bundled),
        "version": int(desc.version),
        "description": desc.description,
        "mesh_url": f"/api/objects/{desc.name}/mesh",
        "part_names": sorted(desc.functional_parts),
    }
    if brief:
        return out
    out.update(
        com=[float(x) for x in desc.com],
        inertia=[[float(x) for x in row] for row in desc.inertia],
        functional_parts={
            n: {
                "center": [float(x) for x in r.center],
                "half_extents": [float(x) for x in r.half_extents],
                "kind": r.kind,
                "description": r.description,
            }
            for n, r in desc.functional_parts.items()
        },
        collision_parts=[f"/api/objects/{desc.name}/collision/{i}" for i in range(len(desc.collision_parts))],
        mass_source=desc.mass_source,
        notes=list(desc.notes),
        units={"length": "m (after scale)", "mass": "kg", "inertia": "kg m^2 about the centre of mass"},
    )
    return out


def _load(name: str):
    if not name or "/" in name or "\\" in name or name.startswith("."):
        raise NotFoundError(f"no object {name!r}")
    return load_object(name)


@router.get("/api/objects", response_model=ObjectPage, response_model_exclude_unset=True)
def list_objects(
    studio: Studio,
    _: AnnotatorUser,
    category: str | None = None,
    limit: Annotated[int, Query(ge=1, le=1000, description="objects per page")] = 500,
    offset: Offset = 0,
) -> dict:
    """The library by name, a page at a time (``next_offset``: the next page's ``offset``, null on the last), as
    ``GET /api/grasps`` pages: a generated library holds hundreds. ``category`` filters before paging; an object
    whose description cannot be read is listed with its ``error``, so it is not silently missing."""
    items = []
    for name in library.list_objects():
        try:
            view = object_view(_load(name), brief=True)
        except UserError as exc:
            items.append({"name": name, "error": str(exc)})
            continue
        if category is None or view["category"] == category:
            items.append(view)
    end = offset + limit
    return {
        "items": items[offset:end],
        "total": len(items),
        "offset": offset,
        "limit": limit,
        "next_offset": end if end < len(items) else None,
    }


@router.get("/api/objects/{name}", response_model=ObjectDetail, response_model_exclude_unset=True)
def get_object(name: Name, _: AnnotatorUser) -> dict:
    return object_view(_load(name))


def _mesh_response(path, name: str) -> FileResponse:
    if not path or not path.is_file():
        raise NotFoundError(f"object {name!r} has no such mesh file")
    media = mimetypes.guess_type(path.name)[0] or "application/octet-stream"
    return FileResponse(path, media_type=media, filename=f"{name}{path.suffix.lower()}")


@router.get("/api/objects/{name}/mesh", response_class=FileResponse, responses=_MESH)
def object_mesh(name: Name, _: AnnotatorUser) -> FileResponse:
    """The visual mesh file (units: the file's; multiply by ``scale`` for metres)."""
    desc = _load(name)
    return _mesh_response(desc.visual_mesh, name)


@router.get("/api/objects/{name}/collision/{index}", response_class=FileResponse, responses=_MESH)
def object_collision(
    name: Name,
    index: Index,
    _: AnnotatorUser,
) -> FileResponse:
    """One convex collision part (units: the file's; multiply by ``scale``)."""
    desc = _load(name)
    if not 0 <= index < len(desc.collision_parts):
        raise NotFoundError(
            f"object {name!r} has {len(desc.collision_parts)} collision parts, no part {index}"
        )
    return _mesh_response(desc.collision_parts[index], f"{name}_collision_{index}")


@router.post("/api/objects", status_code=201, response_model=ObjectDetail, response_model_exclude_unset=True)
async def upload_object(
    studio: Studio,
    category: Annotated[str, Form(description="bottle, mug, drill, spray_bottle, flashlight or other")],
    actor: AdminUser,
    file: Annotated[
        UploadFile, File(description="a mesh (OBJ, STL, PLY, GLB, OFF) or an MJCF/URDF with one body")
    ],
    name: Annotated[str | None, Form()] = None,
    scale: Annotated[float, Form(gt=0, description="metres per file unit")] = 1.0,
    up_axis: Annotated[
        str, Form(description="the file's axis that points up: z, y (glTF/GLB, many OBJ exports), x, -x, -y, -z")
    ] = "z",
    mass: float | None = Form(None, gt=0, description="kg (default: density x volume)"),
    force: Annotated[bool, Form(description="replace an imported object of the same name")] = False,
    part: Annotated[
        list[str] | None, Form(description=f"functional parts (repeat the field): {PART_SPEC_HELP}")
    ] = None,
) -> dict:
    settings = studio.settings
    filename = check_type(file, OBJECT_TYPES, OBJECT_SUFFIXES)
    functional = parse_part_specs(part or [])  # a typo is a 400 before the upload is read
    up_axis = parse_up_axis(up_axis, field="up_axis")

    def work() -> dict:
        with saved_upload(file, settings.cache_dir / "uploads", filename, settings.max_upload_bytes) as path:
            result = import_object(
                path,
                category,
                name=name or None,
                scale=scale,
                up_axis=up_axis,
                mass=mass,
                force=force,
                functional=functional,
                confine=path.parent,  # the upload's own folder: its only files
            )
        desc = result.description
        try:
            with session_scope(studio.engine) as s:
                existing = s.scalar(sa.select(GraspObject).where(GraspObject.name == desc.name))
                if existing is None:
                    queries.register_object(
                        s,
                        desc.name,
                        desc.category,
                        scale=float(desc.scale),
                        mesh=desc.visual_mesh,
                        mesh_name=desc.visual_mesh.name,
                        store=FileStore(settings.file_store),
                        meta={"mass": float(desc.mass), "radius": float(desc.radius)},
                        actor=s.get(User, actor.id),
                    )
        except BaseException:
            if not force:
                remove_object(desc.name)
            raise
        view = object_view(desc)
        view["notes"] = list(result.notes)
        return view

    return await run_in_threadpool(work)


@router.delete("/api/objects/{name}", response_model=Deleted, response_model_exclude_unset=True)
def delete_object(name: Name, studio: Studio, actor: AdminUser) -> dict:
    """Remove an imported object (bundled objects are generated and read-only: 409); refused (409) while grasps or
    sessions not ended use it, as ``ufg objects remove`` without ``--force``. Its database row stays while ended
    sessions name it."""
    if _load(name).bundled:
        raise ConflictError(f"{name!r} is a bundled object and cannot be removed")
    with session_scope(studio.engine) as s:
        usage = queries.library_usage(s, obj=name)
        if usage.needs_model:
            raise ConflictError(f"object {name!r} is used by {usage.text()}: it cannot be removed")
        row = s.scalar(sa.select(GraspObject).where(GraspObject.name == name))
        if row is not None and not usage.sessions:
            s.delete(row)
        queries.audit(s, actor.id, "object.delete", "object", name, {"registered": row is not None})
        remove_object(name)  # last: if it fails, the row and the audit entry roll back
    return {"deleted": name}


class PartBody(BaseModel):
    """A functional part: an axis-aligned box in the object frame (metres), as ``ufg objects part --set``."""

    center: list[float] = Field(description="box centre x, y, z (m, object frame)")
    half_extents: list[float] = Field(description="half sizes x, y, z (m, > 0)")
    description: str = Field("", max_length=500)


_parts_lock = threading.Lock()  # object.toml is rewritten whole: one edit at a time in this process


def _edit_parts(studio: Studio, actor: CurrentUser, name: str, add: dict | None, remove: list[str]) -> dict:
    _load(name)  # 404 for an unknown object
    with _parts_lock:
        desc = set_parts(name, add=add, remove=remove)
    told = studio.sessions.refresh_object_parts(desc)
    with session_scope(studio.engine) as s:
        detail = {"set": sorted(add or {}), "removed": remove, "live_sessions": told}
        queries.audit(s, actor.id, "object.parts", "object", name, detail)
    view = object_view(desc)
    view["live_sessions_updated"] = told
    return view


@router.put(
    "/api/objects/{name}/parts/{part}",
    response_model=ObjectPartsEdited,
    response_model_exclude_unset=True,
)
async def put_part(
    name: Name, part: Name, body: PartBody, studio: Studio, actor: AdminUser
) -> dict:
    """Add or replace functional part ``part`` of an imported object (bundled objects are refused); the box must
    touch the object. Live sessions on the object label their contacts with it from their next frame."""
    region = make_part(part, body.center, body.half_extents, body.description)
    return await run_in_threadpool(_edit_parts, studio, actor, name, {part: region}, [])


@router.delete(
    "/api/objects/{name}/parts/{part}",
    response_model=ObjectPartsEdited,
    response_model_exclude_unset=True,
)
async def delete_part(
    name: Name, part: Name, studio: Studio, actor: AdminUser
) -> dict:
    """Remove functional part ``part`` of an imported object (404 when it has no such part)."""

    def work() -> dict:
        if part not in _load(name).functional_parts:
            raise NotFoundError(f"object {name!r} has no functional part {part!r}")
        return _edit_parts(studio, actor, name, None, [part])

    return await run_in_threadpool(work)
