"""Mass properties of an object from its mesh: centre of mass, inertia about it, characteristic radius.

Uniform density. A watertight mesh gives its own volume integrals (``source = "mesh"``); a mesh with holes has no
well-defined inside, so its convex hull is used instead (``source = "convex_hull"``) and the caller says so. The
inertia is scaled to the given mass: ``I = mass / volume * I_unit_density``. Lengths in metres, mass kg, inertia
kg m^2 about the centre of mass, object-frame axes. ``radius`` = the largest distance from the centre of mass to a
surface vertex: the characteristic length L the grasp module divides torques by.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh

from server.objects.errors import ObjectError

#: Default density for imported objects when no mass is given (kg/m^3): hollow/filled household objects.
DEFAULT_DENSITY = 500.0


@dataclass(frozen=True)
class MassProperties:
    """``mass`` kg, ``com (3,)`` m, ``inertia (3,3)`` kg m^2 about ``com``, ``volume`` m^3, ``radius`` m, ``source``."""

    mass: float
    com: np.ndarray
    inertia: np.ndarray
    volume: float
    radius: float
    source: str


def solid_for_mass(mesh: trimesh.Trimesh) -> tuple[trimesh.Trimesh, str]:
    """The solid whose volume integrals are used: the mesh when watertight, else its convex hull."""
    if mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0:
        return mesh, "mesh"
    return mesh.convex_hull, "convex_hull"


def mass_properties(
    mesh: trimesh.Trimesh,
    mass: float | None = None,
    density: float = DEFAULT_DENSITY,
    surface_points: np.ndarray | None = None,
) -> MassProperties:
    """Mass properties of ``mesh`` (metres) with total ``mass`` (kg) or, when ``mass`` is None, ``density``.

    ``surface_points`` (n,3) are the points the radius is measured to (default the mesh's vertices).
    """
    solid, source = solid_for_mass(mesh)
    volume = float(solid.volume)
    if not np.isfinite(volume) or volume <= 0:
        raise ObjectError("the mesh encloses no volume: mass properties are undefined", code="unrepairable")
    if mass is None:
        if not np.isfinite(density) or density <= 0:
            raise ObjectError(f"density must be > 0 kg/m^3, got {density}", code="bad_mass")
        mass = density * volume
    if not np.isfinite(mass) or mass <= 0:
        raise ObjectError(f"mass must be > 0 kg, got {mass}", code="bad_mass")
    com = np.asarray(solid.center_mass, dtype=float)
    unit_inertia = np.asarray(solid.moment_inertia, dtype=float)  # density 1, about the centre of mass
    inertia = unit_inertia * (mass / volume)
    inertia = 0.5 * (inertia + inertia.T)
    pts = np.asarray(mesh.vertices if surface_points is None else surface_points, dtype=float)
    radius = float(np.max(np.linalg.norm(pts - com, axis=1)))
    return MassProperties(mass=float(mass), com=com, inertia=inertia, volume=volume, radius=radius, source=source)


def principal_moments(inertia: np.ndarray) -> np.ndarray:
    """Eigenvalues of ``inertia`` (3,), ascending, kg m^2."""
    return np.linalg.eigvalsh(np.asarray(inertia, dtype=float))


def satisfies_triangle_inequality(inertia: np.ndarray, tol: float = 1e-9) -> bool:
    """A physical rigid body has principal moments with ``I1 + I2 >= I3`` (MuJoCo checks the same)."""
    a, b, c = principal_moments(inertia)
    return bool(a > 0 and a + b >= c * (1 - tol))
