"""Unit check for imported meshes: a hand-held object is between 1 cm and 1 m across.

Mesh files carry no units. A mug 300 units tall was modelled in millimetres; one 0.3 units tall, in metres. The check
looks at the largest bounding-box side *after* ``--scale`` and, when it is out of range, names the scale that brings
it into the range of objects a robot hand grasps (mm 0.001, cm 0.01, inch 0.0254, or the opposite direction).
"""

from __future__ import annotations

import numpy as np

from server.objects.errors import ObjectError

MIN_SIZE_M = 0.01
MAX_SIZE_M = 1.0
#: The typical range a suggestion should land in (metres).
_TYPICAL = (0.03, 0.5)
_CANDIDATES: tuple[tuple[float, str], ...] = (
    (0.001, "millimetres"),
    (0.01, "centimetres"),
    (0.0254, "inches"),
    (0.1, "decimetres"),
    (10.0, "a scaled-down (normalised) mesh"),
    (100.0, "a scaled-down (normalised) mesh"),
    (1000.0, "a scaled-down (normalised) mesh"),
)


def suggest_scale(largest_side: float) -> tuple[float, str] | None:
    """The unit scale that makes ``largest_side`` (file units) a typical hand-held size, with the unit's name."""
    for factor, unit in _CANDIDATES:
        if _TYPICAL[0] <= largest_side * factor <= _TYPICAL[1]:
            return factor, unit
    return None


def check_units(extents: np.ndarray, scale: float, what: str = "mesh") -> float:
    """Raise ``units`` unless the largest side of ``extents * scale`` is in [1 cm, 1 m]; returns that side (m)."""
    if not np.isfinite(scale) or scale <= 0:
        raise ObjectError(f"--scale must be a positive number, got {scale}", code="units")
    side_file = float(np.max(extents))
    side = side_file * scale
    if MIN_SIZE_M <= side <= MAX_SIZE_M:
        return side
    suggestion = suggest_scale(side_file)
    hint = ""
    if suggestion is not None:
        factor, unit = suggestion
        hint = (f"; it looks like {'the file is in ' if factor < 1 else ''}{unit}: import it with --scale {factor:g} "
                f"(largest side {side_file * factor:.3f} m)")
    if side > MAX_SIZE_M:
        raise ObjectError(
            f"{what}: the object is {side:.3g} m across at --scale {scale:g}, too large for a hand-held object "
            f"(at most {MAX_SIZE_M:g} m){hint}",
            code="units",
        )
    raise ObjectError(
        f"{what}: the object is {side:.3g} m across at --scale {scale:g}, too small to grasp "
        f"(at least {MIN_SIZE_M:g} m){hint}",
        code="units",
    )
