"""Objects and their categories: register, look up, list.

Part of :mod:`annotation_db.queries` (import from there).
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import sqlalchemy as sa
from sqlalchemy.orm import Session, selectinload

from annotation_db.filestore import FileStore
from annotation_db.models import (
    SPLITS,
    Category,
    GraspObject,
    User,
)
from annotation_db.queries.audit import audit
from annotation_db.queries.files import store_file
from server.errors import ConflictError, NotFoundError, UserError

# --------------------------------------------------------------------------------------------------- objects


def get_or_create_category(session: Session, name: str) -> Category:
    name = (name or "").strip()
    if not name:
        raise UserError("category name must not be empty", code="bad_name")
    cat = session.scalar(sa.select(Category).where(Category.name == name))
    if cat is None:
        cat = Category(name=name)
        session.add(cat)
        session.flush()
    return cat


def register_object(
    session: Session,
    name: str,
    category: str,
    *,
    scale: float = 1.0,
    mesh: bytes | str | Path | None = None,
    mesh_name: str | None = None,
    store: FileStore | None = None,
    split: str | None = None,
    meta: Mapping[str, Any] | None = None,
    actor: User | None = None,
) -> GraspObject:
    """Register an object of ``category``; its mesh goes to the file store. Same name again: ConflictError."""
    if not name or "/" in name:
        raise UserError(f"bad object name {name!r}", code="bad_name")
    if not np.isfinite(scale) or scale <= 0:
        raise UserError(f"object scale must be a positive number, got {scale}", code="bad_scale")
    if split is not None and split not in SPLITS:
        raise UserError(f"split must be one of {SPLITS} or empty, got {split!r}", code="bad_split")
    if session.scalar(sa.select(GraspObject.id).where(GraspObject.name == name)) is not None:
        raise ConflictError(f"object {name!r} already exists")
    mesh_sha = None
    if mesh is not None:
        if store is None:
            raise UserError("a file store is needed to keep the object's mesh")
        stored = store_file(session, store, mesh, name=mesh_name or "")
        mesh_sha = stored.sha256
        mesh_name = mesh_name or stored.original_name
    obj = GraspObject(
        name=name,
        category_id=get_or_create_category(session, category).id,
        scale=float(scale),
        mesh_sha256=mesh_sha,
        mesh_name=mesh_name,
        split=split,
        meta=dict(meta or {}),
    )
    session.add(obj)
    session.flush()
    audit(session, actor, "object.register", "object", obj.id, {"name": name, "category": category})
    return obj


def list_objects(session: Session, category: str | None = None) -> list[GraspObject]:
    query = (
        sa.select(GraspObject)
        .join(Category, Category.id == GraspObject.category_id)
        .order_by(GraspObject.name)
    )
    if category:
        query = query.where(Category.name == category)
    return list(session.scalars(query.options(selectinload(GraspObject.category))))


def list_categories(session: Session) -> list[Category]:
    return list(session.scalars(sa.select(Category).order_by(Category.name)))


def get_object(session: Session, name: str) -> GraspObject:
    obj = session.scalar(sa.select(GraspObject).where(GraspObject.name == name))
    if obj is None:
        raise NotFoundError(f"no object {name!r} in the database (register it first)")
    return obj
