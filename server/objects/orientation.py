"""Which way is up in an imported mesh: ``--up-axis``, and a hint when an upright object seems to lie on its side.

The studio's object frame is Z-up: the scripted power grasps close around a vertical axis, the drop test and the
optional table stand the object on its base. Mesh files do not say which axis is up, and many are Y-up (glTF/GLB by
its specification, OBJ files from Blender's default export, ShapeNet). ``--up-axis y`` turns such a file so that its
+y points along the studio's +z (one of the six axes: ``x, y, z, -x, -y, -z``); the default ``z`` leaves it as it is.

Bottles, spray bottles and flashlights stand with their long axis up; one whose longest side is horizontal is most
likely a file with another up axis, and :func:`lying_hint` says which axis to try.
"""

from __future__ import annotations

import numpy as np

from server.objects.errors import ObjectError

UP_AXES: tuple[str, ...] = ("z", "y", "x", "-z", "-y", "-x")
"""The accepted ``--up-axis`` values: the file's axis that points up."""

UPRIGHT_CATEGORIES: tuple[str, ...] = ("bottle", "spray_bottle", "flashlight")
"""Categories whose objects stand with their longest side vertical (every bundled one does)."""

_ROTATIONS: dict[str, np.ndarray] = {
    "z": np.eye(3),
    "-z": np.diag([1.0, -1.0, -1.0]),  # half a turn about x
    "y": np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]]),  # a quarter turn about +x
    "-y": np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]]),
    "x": np.array([[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]]),  # a quarter turn about -y
    "-x": np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]]),
}


def parse_up_axis(text: str, field: str = "--up-axis") -> str:
    """``text`` as one of :data:`UP_AXES` (case and a leading ``+`` ignored); ``bad_up_axis`` otherwise, naming
    ``field`` (the CLI option, or the upload's form field)."""
    axis = str(text).strip().lower().removeprefix("+")
    if axis not in _ROTATIONS:
        how = " (a negative one with '=': --up-axis=-y)" if field.startswith("--") else ""
        raise ObjectError(
            f"{field} must be one of {', '.join(UP_AXES)}: the file's axis that points up{how}; got {text!r}",
            code="bad_up_axis",
        )
    return axis


def up_rotation(axis: str) -> np.ndarray:
    """The rotation ``(3, 3)`` that takes the file's ``axis`` to +z (a right-handed quarter or half turn), applied to
    points as ``R @ p``."""
    return _ROTATIONS[parse_up_axis(axis)].copy()


def up_transform(axis: str) -> np.ndarray:
    """:func:`up_rotation` as a ``(4, 4)`` homogeneous transform (for ``trimesh.Trimesh.apply_transform``)."""
    t = np.eye(4)
    t[:3, :3] = up_rotation(axis)
    return t


def lying_hint(category: str, extents: np.ndarray) -> str | None:
    """A note when an object of an upright category (:data:`UPRIGHT_CATEGORIES`) has its longest side horizontal
    (``extents``: bounding-box sides x, y, z in any one unit), naming the ``--up-axis`` that would stand it up;
    None otherwise."""
    if category not in UPRIGHT_CATEGORIES:
        return None
    e = np.asarray(extents, dtype=float)
    longest = int(np.argmax(e))
    if longest == 2 or e[longest] <= 1.2 * e[2]:  # already up, or too close to call
        return None
    axis = "xyz"[longest]
    sides = " x ".join(f"{v:.3g}" for v in e)
    return (
        f"a {category.replace('_', ' ')} stands with its long side up, but this one's longest side is along {axis} "
        f"(bounding box {sides}): if the file is not Z-up (glTF/GLB files and many OBJ exports are Y-up), import "
        f"it again with --up-axis {axis} (or --up-axis=-{axis}) --force"
    )
