"""File references inside an uploaded model (URDF ``<mesh filename>``, MJCF ``file=`` / ``meshdir``): an upload may
only ever point at files of its own upload.

An uploaded URDF or MJCF is read on the server, so ``<mesh filename="/srv/secret.obj"/>``, ``file:///...``,
``../../..`` or a link out of the upload folder would make the server read (and then serve back) its own files. With a
``root`` (the upload's own folder), :func:`confined_reference` refuses every such reference *by its form*: absolute,
a URI scheme other than ``package://``, or a path that leaves ``root`` once resolved (``..``, symbolic links), whether
or not the file exists (a refusal must not tell what the server holds). :func:`check_mjcf_references` applies it to
every file reference of an MJCF before MuJoCo opens any of them. Used by the object importer
(:mod:`server.objects.sources`) and the hand importer (:mod:`server.robots.importer`) for uploads; the CLI, run by
someone on the machine, imports local files as before.

A mesh format that names other files (glTF buffers and images, OBJ ``mtllib``) is read with :func:`confined_resolver`.

Public: :class:`OutsideUploadError`, :func:`confined_reference`, :func:`check_mjcf_references`,
:func:`confined_resolver`.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

from lxml import etree
from trimesh.resolvers import FilePathResolver

from server.errors import UserError

_SCHEME = re.compile(r"^([A-Za-z][A-Za-z0-9+.-]*):(//)?")
_PACKAGE = re.compile(r"^package://[^/]*/?", re.IGNORECASE)
MAX_INCLUDE_DEPTH = 8


class OutsideUploadError(UserError):
    """A model file references a file outside its own upload (absolute, ``file://``, ``..``, a link)."""

    code = "outside_upload"


def _shown(ref: str) -> str:
    return repr(ref if len(ref) <= 200 else ref[:197] + "...")


def is_outside_form(ref: str) -> bool:
    """Whether ``ref`` is absolute or a URI (``file://``, ``http://``...; ``package://`` is a relative form)."""
    plain = ref.strip().replace("\\", "/")
    if _PACKAGE.match(plain):
        return False
    if plain.startswith("/") or re.match(r"^[A-Za-z]:/", plain):  # POSIX or Windows absolute
        return True
    return bool(_SCHEME.match(plain))


def confined_reference(ref: str, base: Path, root: Path, what: str = "file reference") -> Path:
    """``ref`` (relative to the folder ``base``) as a path inside ``root``; :class:`OutsideUploadError` naming
    ``ref`` when it is absolute, a URI other than ``package://pkg/...`` (taken relative), holds a NUL, or resolves
    (``..``, links) outside ``root``. The file need not exist (the caller reports a missing file itself)."""
    plain = ref.strip().replace("\\", "/")
    if "\x00" in plain or is_outside_form(plain):
        raise OutsideUploadError(
            f"{what} {_shown(ref)} points outside the upload (absolute paths and URIs are refused): "
            "reference the files of your upload by relative paths and upload them together (a .zip for hands)"
        )
    plain = _PACKAGE.sub("", plain)
    root = Path(os.path.realpath(root))
    target = Path(os.path.realpath(Path(base) / plain))
    if target != root and root not in target.parents:
        raise OutsideUploadError(
            f"{what} {_shown(ref)} points outside the upload ('..' or a link out of it): reference the files of "
            "your upload by relative paths inside it"
        )
    return target


def check_mjcf_references(path: Path, root: Path, depth: int = 0) -> None:
    """Every ``file=`` of the MJCF ``path`` (meshes, textures, height fields, skins, ``<include>``, ``<model>``),
    alone and joined with the ``<compiler>`` folders, and those folders themselves, stay inside ``root``;
    included files inside ``root`` are checked the same way. Parsed without entities or network (XXE)."""
    parser = etree.XMLParser(resolve_entities=False, no_network=True, huge_tree=False)
    try:
        tree = etree.parse(str(path), parser)
    except (etree.XMLSyntaxError, OSError):
        return  # not XML: the reader reports its own error, having opened nothing else
    base = Path(path).parent
    dirs = [""]
    for comp in tree.iter("compiler"):
        for attr in ("assetdir", "meshdir", "texturedir"):
            value = comp.get(attr)
            if value:
                confined_reference(value, base, root, f"<compiler {attr}=...>")
                dirs.append(value)
    for el in tree.iter():
        if not isinstance(el.tag, str):
            continue
        ref = el.get("file")
        if not ref:
            continue
        for folder in dirs:
            target = confined_reference(os.path.join(folder, ref) if folder else ref, base, root, f"<{el.tag} file=...>")
        if el.tag == "include" and depth < MAX_INCLUDE_DEPTH and target.is_file():
            check_mjcf_references(confined_reference(ref, base, root, "<include file=...>"), root, depth + 1)


def confined_resolver(path: Path, root: Path):
    """A trimesh resolver for the mesh file ``path`` that opens only files inside ``root`` (a glTF's buffer
    ``"uri": "/etc/..."`` or an OBJ's ``mtllib ../../x`` is an :class:`OutsideUploadError`)."""
    class _Confined(FilePathResolver):
        def get(self, name: str) -> bytes:
            target = confined_reference(name, Path(self.parent), root, "mesh file reference")
            return super().get(os.path.relpath(target, self.parent))

    return _Confined(str(path))
