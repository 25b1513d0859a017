"""Import any hand: an MJCF ``.xml``, a ``.urdf``, a folder, or a ``.zip`` holding the model and its meshes.

``import_hand(path)`` repairs what real files get wrong, detects fingers / fingertips / palm frame / handedness
(:mod:`server.robots.detect`), derives RTJ's ``J`` from the model, writes a complete ``hand.toml`` next to the repaired
model and its meshes, validates the result and only then moves it into ``settings.hand_store/<name>/``. On any
error nothing is written.

Repairs: mesh/texture paths that are absolute (from another machine), ``package://`` or ``file://`` are found by
basename inside the folder or archive; every referenced file is copied to ``meshes/`` and the model points there;
GLB/glTF/DAE/PLY meshes are converted to OBJ (trimesh); MJCF ``<include>`` files are inlined; URDF files keep
fingertip links and visual geoms (``fusestatic``/``discardvisual`` off at load, see :mod:`server.robots.model`);
a model without actuators gets position servos (``[actuators.generate]``), one per joint that no equality or
``<mimic>`` drives.

Rejected, each with its own :class:`server.errors.UserError`: malformed XML (``HandModelError``), a missing mesh
(``MeshNotFoundError``), a zip entry escaping the folder or a link (``ImportRejectedError`` "zip_slip"), an archive
over ``settings.max_upload_bytes`` (compressed or uncompressed, "too_large"), a model with no movable joints
("no_joints"), a name that is taken (``HandExistsError``, unless ``force``).
"""

from __future__ import annotations

import os
import re
import shutil
import stat
import tempfile
import zipfile
import zlib
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath

import mujoco
import numpy as np
from lxml import etree

from server.core.config import get_settings
from server.core.references import OutsideUploadError, confined_reference
from server.robots import store
from server.robots.coupling import coupling_from_model
from server.robots.description import (
    FINGER_NAMES,
    HAND_TOML,
    FingerSpec,
    GeneratedActuators,
    HandDescription,
    PalmFrame,
    TipKind,
)
from server.robots.detect import Detection, detect_hand, fingertip_pads
from server.robots.errors import HandModelError, HandValidationError, ImportRejectedError, MeshNotFoundError
from server.robots.loader import actuator_ranges, joint_limits, load_hand
from server.robots.model import (
    CONVERTIBLE_MESH_SUFFIXES,
    compile_hand,
    convert_mesh_to_obj,
    file_index,
    find_file,
    urdf_mimic_joints,
)
from server.robots.validate import MOVABLE, check_hand

MESH_DIR = "meshes"
MAX_ZIP_ENTRIES = 5000
MAX_NAME_CHARS = 64
"""A hand name is a folder name and appears in URLs and logs: 1-64 of ``[a-z0-9_.-]``."""
_MJCF_FILE_TAGS = {"mesh": "mesh", "skin": "mesh", "hfield": "mesh", "texture": "texture"}


@dataclass
class ImportResult:
    """What an import did: the stored description, where it went, how fingers were found, what was repaired."""

    desc: HandDescription
    path: Path
    notes: list[str] = field(default_factory=list)
    repairs: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)


def import_hand(
    path: str | Path,
    name: str | None = None,
    *,
    fingers: dict[str, list[str]] | None = None,
    tips: dict[str, str] | None = None,
    handedness: str | None = None,
    force: bool = False,
    model: str | None = None,
    max_bytes: int | None = None,
    confine: bool = False,
) -> ImportResult:
    """Import a hand into the store (see the module docstring); ``fingers``/``tips`` override the detection.
    ``confine``: ``path`` is an upload (the API): a lone model file may then reference only files next to it in
    its own folder, as a zip or folder only its own files (an ``outside_upload`` error names the reference)."""
    src = Path(path).expanduser()
    if not src.exists():
        raise ImportRejectedError(f"{src}: no such file or folder", code="not_found")
    cap = int(max_bytes if max_bytes is not None else get_settings().max_upload_bytes)
    if handedness not in (None, "right", "left"):
        raise ImportRejectedError(
            f"handedness must be 'right' or 'left', got {handedness!r}", code="bad_option"
        )
    for f in [*(fingers or {}), *(tips or {})]:
        if f not in FINGER_NAMES:
            raise ImportRejectedError(
                f"unknown finger {f!r}; use {', '.join(FINGER_NAMES)}", code="bad_option"
            )

    with tempfile.TemporaryDirectory(prefix="ufg-hand-") as unpack:
        if src.is_file() and src.suffix.lower() == ".zip":
            root = _safe_extract(src, Path(unpack), cap)
            model_file = _find_model(root, model, handedness)
            confined: Path | None = root
        elif src.is_dir():
            root = src.resolve()
            model_file = _find_model(root, model, handedness)
            confined = root
        elif src.suffix.lower() in (".xml", ".urdf", ".mjcf"):
            root = src.resolve().parent
            model_file = src.resolve()
            confined = root if confine else None
        else:
            raise ImportRejectedError(
                f"{src.name}: expected an MJCF .xml, a .urdf, a folder or a .zip", code="unknown_type"
            )
        fmt = _model_format(model_file)
        hand_name = _hand_name(name, model_file, fmt)
        store.check_name_free(hand_name, force)
        staging = store.new_staging_dir()
        try:
            result = _build(staging, model_file, fmt, confined, hand_name, fingers, tips, handedness)
            final = store.install(staging, hand_name, force)
        except BaseException:
            shutil.rmtree(staging, ignore_errors=True)
            raise
    desc = load_hand(final / HAND_TOML)
    result.desc = desc
    result.path = final
    return result


# ---------------------------------------------------------------------------------------------------------------
# archive and model discovery
# ---------------------------------------------------------------------------------------------------------------


def _safe_extract(archive: Path, dest: Path, cap: int) -> Path:
    size = archive.stat().st_size
    if size > cap:
        raise ImportRejectedError(
            f"{archive.name} is {size} bytes, over the {cap}-byte limit", code="too_large"
        )
    try:
        zf = zipfile.ZipFile(archive)
    except zipfile.BadZipFile as exc:
        raise ImportRejectedError(
            f"{archive.name} is not a valid zip archive: {exc}", code="bad_zip"
        ) from exc
    with zf:
        infos = zf.infolist()
        if len(infos) > MAX_ZIP_ENTRIES:
            raise ImportRejectedError(
                f"{archive.name} has {len(infos)} entries (limit {MAX_ZIP_ENTRIES})", code="too_large"
            )
        total = 0
        for info in infos:
            name = info.filename
            parts = PurePosixPath(name.replace("\\", "/")).parts
            if name.startswith(("/", "\\")) or re.match(r"^[A-Za-z]:", name) or ".." in parts:
                raise ImportRejectedError(
                    f"{archive.name}: entry {name!r} escapes the archive folder", code="zip_slip"
                )
            mode = info.external_attr >> 16
            if stat.S_ISLNK(mode):
                raise ImportRejectedError(
                    f"{archive.name}: entry {name!r} is a symbolic link", code="zip_slip"
                )
            total += info.file_size
            if total > cap:
                raise ImportRejectedError(
                    f"{archive.name} unpacks to more than {cap} bytes (limit settings.max_upload_bytes)",
                    code="too_large",
                )
        dest = dest.resolve()
        unpacked = 0
        for info in infos:
            target = (dest / info.filename).resolve()
            if dest not in target.parents and target != dest:
                raise ImportRejectedError(
                    f"{archive.name}: entry {info.filename!r} escapes the folder", code="zip_slip"
                )
            if info.is_dir():
                target.mkdir(parents=True, exist_ok=True)
                continue
            target.parent.mkdir(parents=True, exist_ok=True)
            written = _extract_entry(zf, info, target, archive.name, cap - unpacked)
            unpacked += written
    return dest


def _extract_entry(zf: zipfile.ZipFile, info: zipfile.ZipInfo, target: Path, archive: str, room: int) -> int:
    """Unpack one entry, counting what it really holds (its header may lie: says 10 bytes, holds 300 MiB): past
    ``room`` bytes, a bad CRC or a broken stream it is an :class:`ImportRejectedError`; returns the bytes written."""
    written = 0
    try:
        with zf.open(info) as fin, open(target, "wb") as fout:
            while chunk := fin.read(1 << 20):
                written += len(chunk)
                if written > room:
                    raise ImportRejectedError(
                        f"{archive}: entry {info.filename!r} unpacks to more than its stated size and the "
                        "upload limit (settings.max_upload_bytes)",
                        code="too_large",
                    )
                fout.write(chunk)
    except (zipfile.BadZipFile, zlib.error, EOFError, NotImplementedError, RuntimeError) as exc:
        raise ImportRejectedError(
            f"{archive}: entry {info.filename!r} is damaged or not what its header says ({exc})", code="bad_zip"
        ) from None
    return written


def _find_model(root: Path, model: str | None, handedness: str | None) -> Path:
    if model:
        candidate = (root / model).resolve()
        if not candidate.is_file() or root not in candidate.parents:
            raise ImportRejectedError(
                f"--model {model!r} is not a file inside the archive/folder", code="no_model"
            )
        return candidate
    candidates = []
    for dirpath, dirnames, filenames in os.walk(root):
        dirnames[:] = [d for d in dirnames if not d.startswith((".", "__MACOSX"))]
        for f in filenames:
            if f.lower().endswith((".urdf", ".xml")):
                p = Path(dirpath, f)
                kind = _sniff(p)
                if kind:
                    candidates.append((p, kind))
    if not candidates:
        raise ImportRejectedError(
            "no MJCF (.xml with <mujoco><worldbody><body>) or URDF (.urdf) model found", code="no_model"
        )
    if len(candidates) == 1:
        return candidates[0][0]
    want = handedness or "right"

    def score(item: tuple[Path, str]) -> tuple:
        p, _ = item
        low = p.name.lower()
        return (
            "scene" not in low,
            want in low,
            "left" not in low if want == "right" else True,
            -len(p.parts),
            low,
        )

    return max(candidates, key=score)[0]


def _sniff(path: Path) -> str | None:
    try:
        root = _parse(path)
    except HandModelError:  # a broken model is still the model: report its XML error, not "no model found"
        head = path.read_bytes()[:4096].decode("utf-8", "replace")
        return "broken" if path.suffix.lower() == ".urdf" or "<mujoco" in head or "<robot" in head else None
    if root.tag == "robot" and root.find("joint") is not None:
        return "urdf"
    if (
        root.tag == "mujoco"
        and root.find("worldbody") is not None
        and root.find("worldbody").find("body") is not None
    ):
        return "mjcf"
    return None


def _model_format(path: Path) -> str:
    root = _parse(path)
    if root.tag == "robot":
        return "urdf"
    if root.tag == "mujoco":
        return "mjcf"
    raise ImportRejectedError(
        f"{path.name}: root element <{root.tag}> is neither <mujoco> (MJCF) nor <robot> (URDF)",
        code="unknown_type",
    )


def _parse(path: Path):
    parser = etree.XMLParser(resolve_entities=False, no_network=True, remove_comments=False)
    try:
        return etree.parse(str(path), parser).getroot()
    except etree.XMLSyntaxError as exc:
        raise HandModelError(f"{path.name}: malformed XML: {exc}", code="malformed_xml") from exc


def _hand_name(name: str | None, model_file: Path, fmt: str) -> str:
    raw = name
    if not raw:
        root = _parse(model_file)
        raw = root.get("model") if fmt == "mjcf" else None
        raw = raw or model_file.stem
    clean = re.sub(r"[^A-Za-z0-9_.-]+", "_", raw).strip("._-").lower()
    if not clean:
        raise ImportRejectedError(f"cannot make a hand name from {raw[:80]!r}; pass --name", code="bad_name")
    if (name and clean != name) or len(clean) > MAX_NAME_CHARS:
        shown = (name or clean)[:40] + ("..." if len(name or clean) > 40 else "")
        raise ImportRejectedError(
            f"hand name {shown!r}: use 1-{MAX_NAME_CHARS} lower-case letters, digits, '_', '-', '.'"
            + ("" if name else " (made from the file; pass --name)"),
            code="bad_name",
        )
    return clean


# ---------------------------------------------------------------------------------------------------------------
# building the stored hand
# ---------------------------------------------------------------------------------------------------------------


@dataclass
class _Ref:
    model_path: Path
    model_format: str
    actuator_names: list[str] = field(default_factory=list)
    generated_actuators: GeneratedActuators | None = None
    mirrored_from: str | None = None
    palm: PalmFrame = field(default_factory=lambda: PalmFrame("world", np.zeros(3), np.array([1.0, 0, 0, 0])))


def _build(staging, model_file, fmt, confined, name, fingers, tips, handedness) -> ImportResult:
    repairs: list[str] = []
    copier = _MeshCopier(staging / MESH_DIR, model_file.parent, confined, repairs)
    if fmt == "mjcf":
        out = staging / (model_file.stem + ".xml")
        _write_mjcf(model_file, out, copier)
    else:
        out = staging / (model_file.stem + ".urdf")
        _write_urdf(model_file, out, copier)
    copier.raise_missing()

    model = compile_hand(_Ref(out, fmt))
    joints = [model.joint(j).name for j in range(model.njnt) if int(model.jnt_type[j]) in MOVABLE]
    if not joints:
        raise ImportRejectedError(
            f"{model_file.name} has no movable (hinge or slide) joints", code="no_joints"
        )
    unnamed = [j for j in range(model.njnt) if int(model.jnt_type[j]) in MOVABLE and not model.joint(j).name]
    if unnamed:
        raise ImportRejectedError(
            f"{model_file.name}: {len(unnamed)} movable joint(s) have no name", code="unnamed"
        )

    overrides = _finger_overrides(model, fingers or {}, tips or {})
    detection = _detect(model, handedness, model_file, overrides, tips or {})
    pads = {f: v for f, v in fingertip_pads(model, detection.fingers).items() if f not in (tips or {})}
    if pads:
        taken = _element_names(model)
        new_tips = _add_tip_markers(out, fmt, pads, taken)
        for f, (tip, kind) in new_tips.items():
            detection.fingers[f] = FingerSpec(detection.fingers[f].joints, tip, kind)
        repairs.append(
            "added fingertip pads at the distal end of "
            + ", ".join(f"{pads[f][0]} ({tip})" for f, (tip, _) in new_tips.items())
            + ": those tip bodies sit on a joint"
        )
        model = compile_hand(_Ref(out, fmt))
    actuators = [model.actuator(a).name for a in range(model.nu)]
    generated = None
    if any(not a for a in actuators):
        raise ImportRejectedError(
            f"{model_file.name}: actuators without a name cannot be referenced", code="unnamed"
        )
    if not actuators:
        followers = {model.joint(model.eq_obj1id[e]).name for e in range(model.neq)
                     if int(model.eq_type[e]) == int(mujoco.mjtEq.mjEQ_JOINT)}  # fmt: skip
        if fmt == "urdf":
            followers |= {m.joint for m in urdf_mimic_joints(out)}
        driven = [j for j in joints if j not in followers]
        actuators = [f"{j}_act" for j in driven]
        generated = GeneratedActuators(driven)
        repairs.append(
            f"the model has no actuators: added {len(driven)} position servos ([actuators.generate])"
        )
        model = compile_hand(_Ref(out, fmt, actuators, generated))
    limits = joint_limits(model, joints, {})
    J = coupling_from_model(model, joints, actuators, urdf_mimic_joints(out) if fmt == "urdf" else ())
    desc = HandDescription(
        name=name,
        version=1,
        handedness=detection.handedness,
        model_path=out,
        model_format=fmt,
        joint_names=joints,
        fingers=detection.fingers,
        palm=detection.palm,
        limits=limits,
        actuator_names=actuators,
        actuator_ranges=actuator_ranges(model, actuators, joints, limits, None),
        coupling=J,
        description=f"imported from {model_file.name}",
        coupling_source="matrix",
        generated_actuators=generated,
    )
    header = (
        f"# Imported by `ufg hands import` from {model_file.name}.\n"
        "# Detected: "
        + "; ".join(detection.notes)
        + "\n"
        + "".join(f"# Repair: {r}\n" for r in repairs)
        + "# [mapping] is left empty: the retargeting module derives a default JAM mapping.\n\n"
    )
    (staging / HAND_TOML).write_text(
        header + desc.to_toml(out.name, explicit_coupling=True), encoding="utf-8"
    )
    try:
        stored = load_hand(staging / HAND_TOML)
    except HandValidationError as exc:
        raise ImportRejectedError(
            f"the detected description of {model_file.name} is invalid ({exc}); pass --finger/--tip to fix it",
            code="invalid",
        ) from exc
    report = check_hand(stored, compile_hand(stored))
    warnings = [*report.warnings, *(f"check: {e}" for e in report.errors)]
    return ImportResult(stored, staging, detection.notes, repairs, warnings)


def _detect(model, handedness, model_file, overrides, tips) -> Detection:
    try:
        xml = _parse(model_file)
        hint = f"{model_file.stem} {xml.get('model') or xml.get('name') or ''}"
        det = detect_hand(model, handedness=handedness, name_hint=hint, overrides=overrides)
    except ValueError as exc:
        raise ImportRejectedError(f"{model_file.name}: {exc}", code="no_joints") from exc
    for f, tip in tips.items():
        if f in det.fingers and f not in overrides:
            det.fingers[f] = FingerSpec(det.fingers[f].joints, tip, _tip_kind(model, tip))
        elif f not in det.fingers:
            raise ImportRejectedError(
                f"--tip {f}=...: no {f} finger was detected; give --finger {f}=j1,j2,...", code="bad_option"
            )
    return det


def _element_names(model) -> set[str]:
    names = set()
    for kind, count in ((mujoco.mjtObj.mjOBJ_BODY, model.nbody), (mujoco.mjtObj.mjOBJ_SITE, model.nsite),
                        (mujoco.mjtObj.mjOBJ_JOINT, model.njnt), (mujoco.mjtObj.mjOBJ_GEOM, model.ngeom)):  # fmt: skip
        names |= {mujoco.mj_id2name(model, kind, i) for i in range(count)}
    return names


def _add_tip_markers(
    out: Path, fmt: str, pads: dict[str, tuple[str, np.ndarray]], taken: set[str]
) -> dict[str, tuple[str, TipKind]]:
    """Write a site (MJCF) or a fixed child link (URDF) named ``<finger>_tip`` at each pad; returns finger -> (name, kind)."""
    root = _parse(out)
    result: dict[str, tuple[str, TipKind]] = {}
    for f, (body, pos) in pads.items():
        name = f"{f}_tip"
        while name in taken:
            name = "ufg_" + name
        taken.add(name)
        xyz = " ".join(f"{v:.6g}" for v in pos)
        if fmt == "mjcf":
            el = next((b for b in root.iter("body") if b.get("name") == body), None)
            if el is None:
                continue
            etree.SubElement(el, "site", name=name, pos=xyz, size="0.004", group="4", rgba="1 0.3 0.3 0.5")
            result[f] = (name, "site")
        else:
            link = etree.SubElement(root, "link", name=name)
            link.tail = "\n"
            joint = etree.SubElement(root, "joint", name=f"{name}_fixed", type="fixed")
            etree.SubElement(joint, "parent", link=body)
            etree.SubElement(joint, "child", link=name)
            etree.SubElement(joint, "origin", xyz=xyz, rpy="0 0 0")
            result[f] = (name, "body")
    etree.ElementTree(root).write(str(out), xml_declaration=fmt == "urdf", encoding="utf-8")
    return result


def _finger_overrides(model, fingers: dict[str, list[str]], tips: dict[str, str]) -> dict[str, FingerSpec]:
    out = {}
    for f, joints in fingers.items():
        for j in joints:
            jid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, j)
            if jid < 0 or int(model.jnt_type[jid]) not in MOVABLE:
                raise ImportRejectedError(
                    f"--finger {f}: {j!r} is not a movable joint of the model", code="bad_option"
                )
        if not joints:
            raise ImportRejectedError(f"--finger {f}: give at least one joint", code="bad_option")
        if f in tips:
            tip = tips[f]
        else:  # the deepest leaf below the last joint's body
            b = int(model.jnt_bodyid[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, joints[-1])])
            while True:
                kids = [c for c in range(model.nbody) if model.body_parentid[c] == b and c != b]
                if not kids:
                    break
                b = kids[0]
            tip = model.body(b).name
        out[f] = FingerSpec(list(joints), tip, _tip_kind(model, tip))
    return out


def _tip_kind(model: mujoco.MjModel, tip: str) -> TipKind:
    if mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, tip) >= 0:
        return "site"
    if mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, tip) >= 0:
        return "body"
    raise ImportRejectedError(f"--tip {tip!r} is neither a site nor a body of the model", code="bad_option")


class _MeshCopier:
    """Resolves file references (by path or basename) and copies them into ``meshes/`` (converting GLB/DAE...)."""

    def __init__(self, dest: Path, model_dir: Path, confined: Path | None, repairs: list[str]) -> None:
        self.dest = dest
        self.model_dir = model_dir
        self.confined = confined
        self.repairs = repairs
        self.search_root = confined or model_dir
        self.index = file_index(self.search_root)
        self.copied: dict[Path, str] = {}
        self.missing: list[str] = []

    def copy(self, ref: str, subdir: str = "", mesh: bool = True) -> str | None:
        found = find_file(ref, self.model_dir, subdir, self.index)
        if found is None and self.search_root != self.model_dir:
            found = find_file(os.path.basename(ref), self.search_root, "", self.index)
        if found is not None and self.confined is not None and self.confined not in found.parents:
            found = None
        if found is None:
            if self.confined is not None:  # what is not in the upload: refused by its form, absolute or escaping

                what = "model file reference" + (f" (in the <compiler> folder {subdir!r})" if subdir else "")
                try:
                    if subdir:
                        confined_reference(subdir, self.model_dir, self.confined, "<compiler> folder")
                    confined_reference(ref, self.model_dir / subdir, self.confined, what)
                    confined_reference(ref, self.model_dir, self.confined, what)
                except OutsideUploadError as exc:
                    raise ImportRejectedError(str(exc), code="outside_upload") from None
            self.missing.append(ref)
            return None
        if found in self.copied:
            return self.copied[found]
        self.dest.mkdir(parents=True, exist_ok=True)
        suffix = found.suffix.lower()
        key = found.name if not (mesh and suffix in CONVERTIBLE_MESH_SUFFIXES) else found.stem + ".obj"
        stem, ext = os.path.splitext(key)
        i = 1
        while (self.dest / key).exists():
            key = f"{stem}_{i}{ext}"
            i += 1
        if mesh and suffix in CONVERTIBLE_MESH_SUFFIXES:
            (self.dest / key).write_bytes(convert_mesh_to_obj(found))
            self.repairs.append(f"converted {found.name} to OBJ ({key})")
        else:
            shutil.copyfile(found, self.dest / key)
        plain = ref.replace("\\", "/")
        uri_or_abs = bool(re.match(r"^(package|file)://", plain, re.IGNORECASE)) or os.path.isabs(plain)
        direct = not uri_or_abs and (
            (self.model_dir / subdir / plain).is_file() or (self.model_dir / plain).is_file()
        )
        if not direct:
            self.repairs.append(f"{ref} -> {MESH_DIR}/{key} (found by basename)")
        self.copied[found] = key
        return key

    def raise_missing(self) -> None:
        if self.missing:
            where = "the upload" if self.confined is not None else str(self.search_root)
            raise MeshNotFoundError(
                f"{len(set(self.missing))} referenced file(s) not found in {where}: "
                + ", ".join(sorted(set(self.missing))[:8])
            )


def _write_mjcf(src: Path, out: Path, copier: _MeshCopier) -> None:
    root = _parse(src)
    _inline_includes(root, src.parent, copier.confined, depth=0)
    compiler = root.find("compiler")
    meshdir = texturedir = ""
    for comp in root.iter("compiler"):
        assetdir = comp.get("assetdir", "")
        meshdir = comp.get("meshdir", meshdir or assetdir)
        texturedir = comp.get("texturedir", texturedir or assetdir)
    for el in root.iter(*_MJCF_FILE_TAGS):
        ref = el.get("file")
        if not ref:
            continue
        kind = _MJCF_FILE_TAGS[el.tag]
        key = copier.copy(ref, meshdir if kind == "mesh" else texturedir, mesh=el.tag in ("mesh", "skin"))
        if key:
            el.set("file", key)
    if compiler is None:
        compiler = etree.Element("compiler")
        root.insert(0, compiler)
    for comp in root.iter("compiler"):
        for attr in ("assetdir", "meshdir", "texturedir"):
            comp.attrib.pop(attr, None)
    compiler.set("meshdir", MESH_DIR)
    compiler.set("texturedir", MESH_DIR)
    etree.ElementTree(root).write(str(out), xml_declaration=False, encoding="utf-8")


def _inline_includes(root, base: Path, confined: Path | None, depth: int) -> None:
    if depth > 8:
        raise HandModelError("MJCF <include> nesting deeper than 8 levels", code="malformed_xml")
    for inc in list(root.iter("include")):
        ref = inc.get("file", "")
        path = (base / ref).resolve()
        if confined is not None and confined not in path.parents:
            raise ImportRejectedError(f"<include file={ref!r}> points outside the archive", code="zip_slip")
        if not path.is_file():
            raise MeshNotFoundError(f"<include file={ref!r}>: file not found")
        sub = _parse(path)
        _inline_includes(sub, path.parent, confined, depth + 1)
        parent = inc.getparent()
        pos = parent.index(inc)
        parent.remove(inc)
        for i, child in enumerate(list(sub)):
            parent.insert(pos + i, child)


def _write_urdf(src: Path, out: Path, copier: _MeshCopier) -> None:
    root = _parse(src)
    for mesh in root.iter("mesh"):
        ref = mesh.get("filename")
        if not ref:
            continue
        key = copier.copy(ref, "", mesh=True)
        if key:
            mesh.set("filename", f"{MESH_DIR}/{key}")
    etree.ElementTree(root).write(str(out), xml_declaration=True, encoding="utf-8")
