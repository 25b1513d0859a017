"""Grasp quality (pure numpy/scipy) and the grasp record the studio stores.

- :func:`evaluate` (``points, normals into the object, center, torque_length, mu=0.5, rays=6``) ->
  :class:`GraspQuality`: force closure and the Ferrari-Canny epsilon of UniFucGrasp's check.
- Lower level: :func:`friction_cone_forces`, :func:`contact_wrenches`, :func:`hull_force_closure` /
  :func:`hull_closure` (exact, fast), :func:`plain_hull_force_closure` / :func:`plain_hull_closure` (qhull over all
  wrenches, the reference), :func:`lp_force_closure` (the LP cross-check).
- :class:`GraspRecord`: every field of a stored grasp, ``to_dict()`` / ``from_dict()`` JSON-safe and exact.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from server.grasp.closure import (
        ClosureResult,
        hull_closure,
        hull_force_closure,
        plain_hull_closure,
        plain_hull_force_closure,
    )
    from server.grasp.cones import friction_cone_forces, tangent_basis
    from server.grasp.errors import GraspInputError, GraspRecordError
    from server.grasp.lp import lp_closure_margin, lp_force_closure
    from server.grasp.quality import GraspQuality, evaluate, evaluate_contacts
    from server.grasp.record import CONTACT_COLUMNS, GRASP_STATUSES, GraspRecord
    from server.grasp.wrenches import contact_wrenches

# Names load on first use (PEP 562): ``server.grasp.record`` (the grasp schema the database stores) comes without
# the quality math's scipy (``import server.grasp.closure`` alone takes about 1.5 s of scipy.spatial).
_EXPORTS = {
    "ClosureResult": "server.grasp.closure",
    "hull_closure": "server.grasp.closure",
    "hull_force_closure": "server.grasp.closure",
    "plain_hull_closure": "server.grasp.closure",
    "plain_hull_force_closure": "server.grasp.closure",
    "friction_cone_forces": "server.grasp.cones",
    "tangent_basis": "server.grasp.cones",
    "GraspInputError": "server.grasp.errors",
    "GraspRecordError": "server.grasp.errors",
    "lp_closure_margin": "server.grasp.lp",
    "lp_force_closure": "server.grasp.lp",
    "GraspQuality": "server.grasp.quality",
    "evaluate": "server.grasp.quality",
    "evaluate_contacts": "server.grasp.quality",
    "CONTACT_COLUMNS": "server.grasp.record",
    "GRASP_STATUSES": "server.grasp.record",
    "GraspRecord": "server.grasp.record",
    "contact_wrenches": "server.grasp.wrenches",
}

__all__ = [
    "CONTACT_COLUMNS",
    "GRASP_STATUSES",
    "ClosureResult",
    "GraspInputError",
    "GraspQuality",
    "GraspRecord",
    "GraspRecordError",
    "contact_wrenches",
    "evaluate",
    "evaluate_contacts",
    "friction_cone_forces",
    "hull_closure",
    "hull_force_closure",
    "lp_closure_margin",
    "lp_force_closure",
    "plain_hull_closure",
    "plain_hull_force_closure",
    "tangent_basis",
]


def __getattr__(name: str) -> object:
    try:
        module = _EXPORTS[name]
    except KeyError:
        raise AttributeError(f"module 'server.grasp' has no attribute {name!r}") from None
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_EXPORTS))
