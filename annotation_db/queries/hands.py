"""Robot hands: register (from a folder or a description), look up, and what uses them.

Part of :mod:`annotation_db.queries` (import from there).
"""

from __future__ import annotations

import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import sqlalchemy as sa
from sqlalchemy.orm import Session

from annotation_db.filestore import FileStore
from annotation_db.models import (
    AnnotationSession,
    Grasp,
    GraspObject,
    Hand,
    HandFile,
    User,
    utcnow,
)
from annotation_db.queries.audit import audit
from annotation_db.queries.files import store_file
from server.errors import ConflictError, NotFoundError, UserError

# --------------------------------------------------------------------------------------------------- usage


@dataclass(frozen=True)
class LibraryUsage:
    """What in the database uses a hand or an object: ``grasps``, ``sessions`` (all, also ended ones: their rows
    reference it) and ``open_sessions`` (not ended: a live session may still be simulating it)."""

    grasps: int = 0
    sessions: int = 0
    open_sessions: int = 0

    @property
    def needs_model(self) -> bool:
        """Whether removing the hand's/object's files would break something: stored grasps (the reviewer poses
        them from the model) or sessions not ended. Ended sessions only keep a row that names it."""
        return bool(self.grasps or self.open_sessions)

    def text(self) -> str:
        return f"{self.grasps} grasp(s) and {self.sessions} session(s) ({self.open_sessions} not ended)"


def library_usage(session: Session, *, hand: str | None = None, obj: str | None = None) -> LibraryUsage:
    """The grasps and sessions of hand ``hand`` or of object ``obj`` (exactly one; nothing when it was never
    registered in the database)."""
    if (hand is None) == (obj is None):
        raise ValueError("library_usage: give hand or obj")
    model, column = (Hand, "hand_id") if hand is not None else (GraspObject, "object_id")
    row_id = session.scalar(sa.select(model.id).where(model.name == (hand if hand is not None else obj)))
    if row_id is None:
        return LibraryUsage()
    count = sa.func.count()
    grasps = session.scalar(sa.select(count).select_from(Grasp).where(getattr(Grasp, column) == row_id))
    sessions = session.execute(
        sa.select(count, sa.func.count(AnnotationSession.id).filter(AnnotationSession.ended_at.is_(None)))
        .select_from(AnnotationSession)
        .where(getattr(AnnotationSession, column) == row_id)
    ).one()
    return LibraryUsage(int(grasps or 0), int(sessions[0] or 0), int(sessions[1] or 0))


# --------------------------------------------------------------------------------------------------- hands


def register_hand(
    session: Session,
    name: str,
    *,
    joint_names: Sequence[str],
    actuator_names: Sequence[str] = (),
    version: int = 1,
    handedness: str = "right",
    description: Mapping[str, Any] | None = None,
    files: Mapping[str, bytes | str | Path] | None = None,
    model_path: str | None = None,
    store: FileStore | None = None,
    actor: User | None = None,
) -> Hand:
    """Register (or update to a newer ``version``) a robot hand.

    ``description``: the hand.toml content as JSON-able data. ``files``: relative path -> bytes or file path (the
    model and its meshes), kept in ``store``; ``model_path`` names the model among them. Registering the same name
    and version again with the same description is a no-op; a different description needs a higher version.
    """
    if not name or "/" in name:
        raise UserError(f"bad hand name {name!r}", code="bad_name")
    joint_names = [str(j) for j in joint_names]
    if len(set(joint_names)) != len(joint_names) or not joint_names:
        raise UserError(f"hand {name!r}: joint names must be non-empty and unique", code="bad_joints")
    if handedness not in ("right", "left"):
        raise UserError(f"handedness must be 'right' or 'left', got {handedness!r}", code="bad_handedness")
    if files and store is None:
        raise UserError("a file store is needed to keep the hand's files")
    if model_path is not None and model_path not in (files or {}):
        raise UserError(f"model {model_path!r} is not among the hand's files", code="bad_model")
    description = dict(description or {})
    hand = session.scalar(sa.select(Hand).where(Hand.name == name))
    if hand is not None:
        if hand.version == version and hand.description == description and hand.joint_names == joint_names:
            return hand
        if version <= hand.version:
            raise ConflictError(
                f"hand {name!r} version {hand.version} is already registered; bump [hand].version to change it"
            )
        hand.files.clear()
        session.flush()
        action = "hand.update"
    else:
        hand = Hand(name=name)
        session.add(hand)
        action = "hand.register"
    hand.version = version
    hand.handedness = handedness
    hand.joint_names = joint_names
    hand.actuator_names = [str(a) for a in actuator_names]
    hand.description = description
    hand.updated_at = utcnow()
    model_sha = None
    for rel, data in sorted((files or {}).items()):
        if store is None:
            raise RuntimeError(f"hand {name!r}: files given without a FileStore to keep them in")
        stored = store_file(session, store, data, name=Path(rel).name)
        hand.files.append(HandFile(path=rel, sha256=stored.sha256))
        if rel == model_path:
            model_sha = stored.sha256
    hand.model_sha256 = model_sha
    session.flush()
    audit(
        session, actor, action, "hand", hand.id, {"name": name, "version": version, "files": len(files or {})}
    )
    return hand


def get_hand(session: Session, name: str) -> Hand:
    hand = session.scalar(sa.select(Hand).where(Hand.name == name))
    if hand is None:
        raise NotFoundError(f"no hand {name!r} in the database (register it first)")
    return hand


def list_hands(session: Session) -> list[Hand]:
    return list(session.scalars(sa.select(Hand).order_by(Hand.name)))


def register_hand_folder(
    session: Session, folder: str | Path, store: FileStore | None = None, actor: User | None = None
) -> Hand:
    """Register a hand from its folder (``hand.toml`` + model + meshes, the layout of ``assets/hands/<name>/``).

    The description JSON is the parsed hand.toml; joint order from ``[hand].joints``, actuators from
    ``[actuators].names``. With a ``store``, every file of the folder is kept in the content-addressed store.
    """

    folder = Path(folder)
    toml_path = folder / "hand.toml" if folder.is_dir() else folder
    if not toml_path.is_file():
        raise NotFoundError(f"no hand.toml at {toml_path}")
    try:
        description = tomllib.loads(toml_path.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as exc:
        raise UserError(f"{toml_path}: invalid TOML: {exc}", code="bad_hand") from None
    head = description.get("hand") or {}
    name, joints = head.get("name"), head.get("joints")
    if not name or not joints:
        raise UserError(f"{toml_path}: [hand] needs name and joints", code="bad_hand")
    files: dict[str, Path] = {}
    if store is not None:
        root = toml_path.parent
        files = {p.relative_to(root).as_posix(): p for p in sorted(root.rglob("*")) if p.is_file()}
    model = head.get("model")
    return register_hand(
        session,
        name,
        joint_names=joints,
        actuator_names=(description.get("actuators") or {}).get("names") or [],
        version=int(head.get("version", 1)),
        handedness=head.get("handedness", "right"),
        description=description,
        files=files,
        model_path=model if model in files else None,
        store=store,
        actor=actor,
    )
