"""Grasp quality on a real object: contacts on the YCB mug mesh (shared/data/objects/ycb_object_sim, 025_mug).

Fingers touch the real surface where rays from outside hit it; the inward normal is the hit triangle's normal.
Checks: well-spread grasps of the mug body are in force closure, a push from one side and a two-finger pinch are
not, and the fast hull, the plain hull and the LP agree on every case.
"""

from __future__ import annotations

import numpy as np
import pytest

from server.grasp import contact_wrenches, evaluate, hull_closure, lp_force_closure, plain_hull_closure
from tests.conftest import require_shared

pytestmark = pytest.mark.shared


@pytest.fixture(scope="module")
def mug():
    trimesh = pytest.importorskip("trimesh")
    path = require_shared("objects", "ycb_object_sim", "ycb", "025_mug", "textured.obj")
    mesh = trimesh.load(path, force="mesh")
    assert len(mesh.faces) > 1000
    return mesh


def touch(mesh, angles_deg, heights):
    """First surface hit of horizontal rays shot at the mug's vertical axis: (points, inward normals)."""
    a = np.radians(np.asarray(angles_deg, dtype=float))
    z = np.asarray(heights, dtype=float)
    direction = -np.stack([np.cos(a), np.sin(a), np.zeros_like(a)], axis=1)
    origin = -0.3 * direction + np.stack([np.zeros_like(a), np.zeros_like(a), z], axis=1)
    tri = mesh.triangles  # (F, 3, 3)
    e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    points, normals = [], []
    for o, d in zip(origin, direction, strict=True):
        # Moller-Trumbore against every triangle
        pvec = np.cross(d, e2)
        det = np.einsum("ij,ij->i", e1, pvec)
        ok = np.abs(det) > 1e-14
        inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
        tvec = o - tri[:, 0]
        u = np.einsum("ij,ij->i", tvec, pvec) * inv
        qvec = np.cross(tvec, e1)
        v = (qvec @ d) * inv
        t = np.einsum("ij,ij->i", e2, qvec) * inv
        hit = ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 0)
        assert hit.any(), "ray missed the mug"
        first = np.flatnonzero(hit)[np.argmin(t[hit])]
        points.append(o + t[first] * d)
        normal = mesh.face_normals[first]
        normals.append(-normal if normal @ d < 0 else normal)  # into the object: along the ray
    return np.array(points), np.array(normals)


CASES = {
    # name: (angles in degrees about the mug axis (handle at +x), heights in metres, force closure expected)
    "tripod around the body": ([60, 180, 300], [0.0, 0.0, 0.0], True),
    "four fingers at alternating heights": ([45, 135, 225, 315], [0.02, -0.02, 0.02, -0.02], True),
    "five-finger power grasp": ([100, 260, 200, 160, 230], [0.0, 0.0, 0.025, -0.025, 0.0], True),
    "pushed from one side": ([150, 180, 210, 165], [0.02, 0.0, -0.02, 0.01], False),
    "two-finger pinch": ([90, 270], [0.0, 0.0], False),
    "three fingers on the far half": ([120, 240, 180], [0.03, 0.03, -0.03], False),
}


@pytest.mark.parametrize("name", list(CASES))
def test_grasps_of_the_real_mug(mug, name):
    angles, heights, expected = CASES[name]
    points, normals = touch(mug, angles, heights)
    # the hits lie on the mug body, 3-6 cm from its axis
    radial = np.linalg.norm(points[:, :2], axis=1)
    assert np.all((radial > 0.03) & (radial < 0.06)), radial
    center = mug.centroid
    length = float(np.max(np.linalg.norm(mug.vertices - center, axis=1)))
    q = evaluate(points, normals, center, length)
    assert q.force_closure is expected
    assert (q.epsilon > 0) is expected
    W = contact_wrenches(points, normals, center, length)
    ref = plain_hull_closure(W)
    assert hull_closure(W).force_closure == ref.force_closure == lp_force_closure(W) == expected
    assert q.epsilon == pytest.approx(ref.epsilon, abs=1e-9)
