"""Build the MuJoCo spec of a hand: read the MJCF/URDF, resolve its meshes, add what the description asks for.

``hand_spec(desc)`` returns a fresh ``mujoco.MjSpec`` (callers may edit it); ``compile_hand(desc)`` a compiled
``mujoco.MjModel`` (cached per model file). What happens on the way:

- URDF: MuJoCo's URDF defaults would fuse fixed-joint fingertip links and drop visual geoms; a
  ``<mujoco><compiler fusestatic="false" discardvisual="false"/></mujoco>`` extension is injected before parsing.
  URDF ``<mimic>`` joints become joint equality constraints ``q = multiplier q_leader + offset`` (MuJoCo 4's
  URDF parser already makes them; older ones dropped them, so any that is missing is added).
- Meshes and textures are found by their path relative to the model (and ``meshdir``), or, for absolute,
  ``package://`` and ``file://`` paths from another machine, by basename inside the model's folder, and passed to
  MuJoCo as in-memory assets. GLB/glTF/DAE/PLY meshes are converted to OBJ with trimesh.
- ``[actuators.generate]``: position servos for a model without actuators (URDF files have none).
- ``mirrored_from``: the left variant is built by mirroring the right model (see :mod:`server.robots.mirror`).
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import logging
import os
import re
import warnings
from contextlib import contextmanager
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any, ClassVar, Protocol

import mujoco
import numpy as np
from lxml import etree

from server.robots.description import GeneratedActuators, PalmFrame, quat_to_matrix
from server.robots.errors import HandModelError, MeshNotFoundError
from server.robots.mirror import mirror_pose_local, mirror_spec_across_palm

NATIVE_MESH_SUFFIXES = {".stl", ".obj", ".msh"}
CONVERTIBLE_MESH_SUFFIXES = {".glb", ".gltf", ".dae", ".ply", ".off"}
_LOG = logging.getLogger(__name__)
_URI = re.compile(r"^(package|file|model)://", re.IGNORECASE)


class ModelRef(Protocol):
    """What the spec builder needs from a description (``HandDescription`` and ``HandSource`` both qualify).

    Read-only members (the descriptions are frozen dataclasses) and a dataclass (``dataclasses.replace`` makes the
    unmirrored variant).
    """

    __dataclass_fields__: ClassVar[dict[str, Any]]

    @property
    def model_path(self) -> Path: ...
    @property
    def model_format(self) -> str: ...
    @property
    def actuator_names(self) -> list[str]: ...
    @property
    def generated_actuators(self) -> GeneratedActuators | None: ...
    @property
    def mirrored_from(self) -> str | None: ...
    @property
    def palm(self) -> PalmFrame: ...


@dataclass(frozen=True)
class Mimic:
    """A URDF ``<mimic>``: ``q[joint] = multiplier * q[leader] + offset``."""

    joint: str
    leader: str
    multiplier: float = 1.0
    offset: float = 0.0


# ---------------------------------------------------------------------------------------------------------------
# public API
# ---------------------------------------------------------------------------------------------------------------


def hand_spec(desc: ModelRef) -> mujoco.MjSpec:
    """A fresh spec of the hand's model with meshes resolved, mimic couplings, generated actuators and mirroring."""
    spec = _source_spec(Path(desc.model_path), desc.model_format)
    _add_generated_actuators(spec, desc)
    if desc.mirrored_from:
        source_palm = _unmirrored_palm(desc.palm)
        model = compile_hand(dataclasses.replace(desc, mirrored_from=None, palm=source_palm))
        R, p = palm_pose_in_world(model, source_palm)
        mirror_spec_across_palm(spec, p, R[:, 1])
    return spec


def compile_hand(desc: ModelRef) -> mujoco.MjModel:
    """The compiled ``MjModel`` of the hand (a private copy).

    Compiled models are cached by content (model file, every asset's bytes, generated actuators, mirroring), so the
    same hand in a staging folder, the store or a test compiles once per process.
    """
    spec = hand_spec(desc)
    key = _content_key(Path(desc.model_path), spec, desc)
    model = _MODEL_CACHE.get(key)
    if model is None:
        model = _compile(spec, desc.model_path)
        if len(_MODEL_CACHE) >= 32:
            _MODEL_CACHE.pop(next(iter(_MODEL_CACHE)))
        _MODEL_CACHE[key] = model
    return copy.copy(model)


def compile_spec(spec: mujoco.MjSpec, where: str | Path = "model") -> mujoco.MjModel:
    """Compile a spec, turning MuJoCo's compile errors into :class:`HandModelError`."""
    return _compile(spec, where)


def palm_pose_in_world(
    model: mujoco.MjModel, palm: PalmFrame, qpos: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """World pose ``(R (3,3), p (3,))`` of the palm frame at ``qpos`` (default: the model's ``qpos0``)."""
    data = mujoco.MjData(model)
    data.qpos[:] = model.qpos0 if qpos is None else qpos
    mujoco.mj_kinematics(model, data)
    bid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, palm.body)
    if bid < 0:
        raise HandModelError(f"palm body {palm.body!r} is not in the model")
    Rb = data.xmat[bid].reshape(3, 3)
    return Rb @ quat_to_matrix(palm.quat_wxyz), data.xpos[bid] + Rb @ palm.pos


def urdf_mimic_joints(path: Path) -> list[Mimic]:
    """The ``<mimic>`` tags of a URDF (MuJoCo's URDF parser drops them)."""
    root = _parse_xml(Path(path))
    out = []
    for joint in root.iter("joint"):
        mimic = joint.find("mimic")
        if mimic is not None and joint.get("name") and mimic.get("joint"):
            out.append(
                Mimic(
                    joint=joint.get("name"),
                    leader=mimic.get("joint"),
                    multiplier=float(mimic.get("multiplier", "1")),
                    offset=float(mimic.get("offset", "0")),
                )
            )
    return out


def find_file(
    reference: str, model_dir: Path, subdir: str = "", index: dict[str, list[Path]] | None = None
) -> Path | None:
    """Resolve a file reference from a model: relative to ``model_dir/subdir`` or ``model_dir``, else by basename.

    Absolute paths, ``package://`` and ``file://`` URIs from another machine are found by basename inside
    ``model_dir`` (recursively); among several files with that basename the one whose path shares the longest
    tail with the reference wins.
    """
    ref = reference.strip()
    ref_path = _URI.sub("", ref).replace("\\", "/")
    is_uri = bool(_URI.match(ref))
    if not is_uri and not os.path.isabs(ref_path):
        for base in (model_dir / subdir, model_dir):
            candidate = (base / ref_path).resolve()
            if candidate.is_file():
                return candidate
    elif os.path.isabs(ref_path) and Path(ref_path).is_file() and _inside(Path(ref_path), model_dir):
        return Path(ref_path).resolve()
    index = index if index is not None else file_index(model_dir)
    matches = index.get(os.path.basename(ref_path).lower(), [])
    if not matches:
        return None
    parts = [p.lower() for p in ref_path.split("/") if p]

    def shared_tail(p: Path) -> int:
        tail = [x.lower() for x in p.parts]
        n = 0
        while n < min(len(tail), len(parts)) and tail[-1 - n] == parts[-1 - n]:
            n += 1
        return n

    return max(matches, key=lambda p: (shared_tail(p), -len(p.parts)))


def file_index(folder: Path, max_files: int = 20000) -> dict[str, list[Path]]:
    """basename (lower case) -> files under ``folder`` (recursive, hidden folders skipped)."""
    index: dict[str, list[Path]] = {}
    count = 0
    for dirpath, dirnames, filenames in os.walk(folder):
        dirnames[:] = sorted(d for d in dirnames if not d.startswith("."))
        for f in sorted(filenames):
            index.setdefault(f.lower(), []).append(Path(dirpath, f).resolve())
            count += 1
            if count >= max_files:
                return index
    return index


def convert_mesh_to_obj(path: Path) -> bytes:
    """Read any mesh trimesh understands (GLB, glTF, DAE, PLY ...) and return it as OBJ bytes (one mesh)."""
    # lazy: only importing a hand converts meshes, and `import trimesh` alone costs more than all of
    # `import server.robots` (3.7 s against 1.6 s of import time, measured on the loaded 2-core dev machine)
    import trimesh

    try:
        mesh = trimesh.load(str(path), force="mesh")
    except Exception as exc:  # trimesh raises many types for bad files
        raise HandModelError(f"cannot read mesh {path.name}: {exc}") from exc
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise HandModelError(f"mesh {path.name} has no triangles")
    text = trimesh.exchange.obj.export_obj(mesh, include_normals=False, include_texture=False)
    return text.encode() if isinstance(text, str) else text


# ---------------------------------------------------------------------------------------------------------------
# internals
# ---------------------------------------------------------------------------------------------------------------


def _source_spec(path: Path, fmt: str) -> mujoco.MjSpec:
    if not path.is_file():
        raise HandModelError(f"model file {path} does not exist")
    if fmt == "urdf":
        text = _urdf_with_compiler_options(path)
        try:
            spec = mujoco.MjSpec.from_string(text)
        except ValueError as exc:
            raise HandModelError(f"{path.name}: MuJoCo cannot read this URDF: {exc}") from exc
        meshdir = ""
    else:
        _parse_xml(path)  # a clear message for malformed XML
        try:
            spec = mujoco.MjSpec.from_file(str(path))
        except ValueError as exc:
            raise HandModelError(f"{path.name}: MuJoCo cannot read this MJCF: {exc}") from exc
        meshdir = spec.meshdir or ""
    _resolve_assets(spec, path.parent, meshdir, spec.texturedir or meshdir)
    if fmt == "urdf":
        existing = {(e.name1, e.name2) for e in spec.equalities if e.type == mujoco.mjtEq.mjEQ_JOINT}
        for m in urdf_mimic_joints(path):
            if (m.joint, m.leader) in existing:  # this MuJoCo's URDF parser already made it
                continue
            spec.add_equality(
                name=f"mimic_{m.joint}",
                type=mujoco.mjtEq.mjEQ_JOINT,
                name1=m.joint,
                name2=m.leader,
                data=[m.offset, m.multiplier, 0.0, 0.0, 0.0] + [0.0] * 7,
            )
    return spec


def _urdf_with_compiler_options(path: Path) -> str:
    root = _parse_xml(path)
    if root.tag != "robot":
        raise HandModelError(f"{path.name}: a URDF's root element must be <robot>, found <{root.tag}>")
    ext = root.find("mujoco")
    if ext is None:
        ext = etree.Element("mujoco")
        root.insert(0, ext)
    comp = ext.find("compiler")
    if comp is None:
        comp = etree.SubElement(ext, "compiler")
    comp.set("fusestatic", "false")
    comp.set("discardvisual", "false")
    comp.set("strippath", "false")
    for attr in ("meshdir", "assetdir", "texturedir"):
        comp.attrib.pop(attr, None)
    return etree.tostring(root, encoding="unicode")


def _parse_xml(path: Path) -> Any:
    parser = etree.XMLParser(resolve_entities=False, no_network=True, remove_comments=True, huge_tree=False)
    try:
        return etree.parse(str(path), parser).getroot()
    except etree.XMLSyntaxError as exc:
        raise HandModelError(f"{path.name}: malformed XML: {exc}") from exc
    except OSError as exc:
        raise HandModelError(f"{path}: cannot read: {exc}") from exc


def _resolve_assets(spec: mujoco.MjSpec, model_dir: Path, meshdir: str, texturedir: str) -> None:
    """Point every file-backed mesh/texture/hfield/skin at an in-memory asset keyed by a unique basename."""
    assets: dict[str, bytes] = dict(spec.assets or {})
    index: dict[str, list[Path]] | None = None
    missing: list[str] = []
    keys_by_path: dict[Path, str] = {}

    def resolve(element: Any, subdir: str, mesh: bool) -> None:
        nonlocal index
        ref = element.file
        if not ref:
            return
        found = find_file(ref, model_dir, subdir, None if index is None else index)
        if found is None and index is None:
            index = file_index(model_dir)
            found = find_file(ref, model_dir, subdir, index)
        if found is None:
            missing.append(ref)
            return
        if found in keys_by_path:
            element.file = keys_by_path[found]
            return
        suffix = found.suffix.lower()
        if mesh and suffix in CONVERTIBLE_MESH_SUFFIXES:
            data, key = _converted(found), found.stem + ".obj"
        else:
            data, key = found.read_bytes(), found.name
        key = _unique_key(key, assets, data)
        assets[key] = data
        keys_by_path[found] = key
        element.file = key

    for m in spec.meshes:
        resolve(m, meshdir, True)
    for s in spec.skins:
        resolve(s, meshdir, True)
    for h in spec.hfields:
        resolve(h, meshdir, False)
    for t in spec.textures:
        resolve(t, texturedir, False)
    if missing:
        raise MeshNotFoundError(
            f"{len(missing)} file(s) the model refers to are not in {model_dir}: {', '.join(sorted(set(missing))[:8])}"
        )
    spec.meshdir = ""
    spec.texturedir = ""
    spec.assets = assets


@lru_cache(maxsize=64)
def _converted_cached(path: str, mtime: float) -> bytes:
    return convert_mesh_to_obj(Path(path))


def _converted(path: Path) -> bytes:
    return _converted_cached(str(path), path.stat().st_mtime)


def _unique_key(key: str, assets: dict[str, bytes], data: bytes) -> str:
    if key not in assets or assets[key] == data:
        return key
    stem, _dot, ext = key.rpartition(".")
    i = 1
    while f"{stem}_{i}.{ext}" in assets and assets[f"{stem}_{i}.{ext}"] != data:
        i += 1
    return f"{stem}_{i}.{ext}"


def _inside(path: Path, folder: Path) -> bool:
    try:
        path.resolve().relative_to(folder.resolve())
        return True
    except ValueError:
        return False


def _add_generated_actuators(spec: mujoco.MjSpec, desc: ModelRef) -> None:
    gen = desc.generated_actuators
    if gen is None:
        return
    existing = {a.name for a in spec.actuators}
    joints = {j.name: j for j in spec.joints}
    for name, jname in zip(desc.actuator_names, gen.joints, strict=True):
        if name in existing:
            continue
        joint = joints.get(jname)
        if joint is None:
            raise HandModelError(f"[actuators.generate] joint {jname!r} is not in the model")
        if float(joint.armature) <= 0.0:
            joint.armature = float(gen.armature)
        act = spec.add_actuator(name=name, target=jname, trntype=mujoco.mjtTrn.mjTRN_JOINT)
        act.set_to_position(kp=float(gen.kp), kv=float(gen.kv))
        lo, hi = (float(joint.range[0]), float(joint.range[1]))
        if hi > lo:
            act.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
            act.ctrlrange = [lo, hi]
        act.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE
        act.forcerange = [float(gen.forcerange[0]), float(gen.forcerange[1])]


def _quiet_warning(message: str) -> None:
    """MuJoCo warning handler used while compiling: drop the empty-prefix attach notice, log the rest."""
    if "empty prefix" in message:
        return
    if "Attach conflict" in message:  # the scene keeps its own physics options: expected when mounting
        _LOG.debug("MuJoCo: %s", message.strip())
    else:
        _LOG.warning("MuJoCo: %s", message.strip())


@contextmanager
def quiet_mujoco():
    """Within: MuJoCo's C warnings go to logging (minus the empty-prefix attach notice), Python warnings off."""
    previous = mujoco.get_mju_user_warning()
    mujoco.set_mju_user_warning(_quiet_warning)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            yield
    finally:
        mujoco.set_mju_user_warning(previous)


def _compile(spec: mujoco.MjSpec, where: Any) -> mujoco.MjModel:
    with quiet_mujoco():
        try:
            return spec.compile()
        except ValueError as exc:
            msg = str(exc)
            if "file" in msg.lower() and ("open" in msg.lower() or "resource" in msg.lower()):
                raise MeshNotFoundError(f"{Path(str(where)).name}: {msg}") from exc
            raise HandModelError(f"{Path(str(where)).name}: MuJoCo cannot compile the model: {msg}") from exc


def _unmirrored_palm(palm: PalmFrame) -> PalmFrame:
    pos, quat = mirror_pose_local(palm.pos, palm.quat_wxyz)
    return PalmFrame(palm.body, pos, quat)


def _content_key(path: Path, spec: mujoco.MjSpec, desc: ModelRef) -> tuple:
    digest = hashlib.sha1(path.read_bytes())
    for name in sorted(spec.assets or {}):
        digest.update(name.encode())
        digest.update(hashlib.sha1(spec.assets[name]).digest())
    gen = desc.generated_actuators
    gen_key = None
    if gen is not None:
        gen_key = (
            tuple(desc.actuator_names),
            tuple(gen.joints),
            gen.kp,
            gen.kv,
            tuple(np.asarray(gen.forcerange).tolist()),
            gen.armature,
        )
    palm_key = (desc.palm.body, tuple(np.round(desc.palm.pos, 12)), tuple(np.round(desc.palm.quat_wxyz, 12)))
    return (
        digest.hexdigest(),
        desc.model_format,
        gen_key,
        bool(desc.mirrored_from),
        palm_key if desc.mirrored_from else None,
    )


_MODEL_CACHE: dict[tuple, mujoco.MjModel] = {}
