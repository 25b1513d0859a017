"""Left-hand variants by mirroring: the paper annotates with right and left hands from one right-hand model.

The mirror is a reflection ``M`` across the palm's sagittal plane (the plane through the palm centre spanned by the
palm frame's ``x`` (distal) and ``z`` (dorsal) axes). A kinematic tree is mirrored by conjugating every local
transform with the same reflection ``S = diag(1, -1, 1)`` (``T -> S T S``: positions ``p -> S p``, rotations
``R -> S R S``, i.e. quaternion ``(w, x, y, z) -> (w, -x, y, -z)``), which mirrors the whole hand across the world
``xz`` plane; the root bodies are then moved by the rigid motion ``G = M S`` so that the result is the mirror image
across the palm's own sagittal plane. Consequences:

- hinge axes become ``-S a`` (a reflection reverses the sense of rotation; with the sign flip the *same joint value*
  gives the mirrored motion, so limits, actuators, ``J`` and ``W`` carry over unchanged), slide axes ``S a``;
- meshes get a negative ``y`` scale (MuJoCo flips the face winding, so volumes and inertias stay positive);
- the left palm frame sits exactly where the right one was, with ``x`` distal, ``z`` dorsal, ``y = z x x``
  (for a left hand ``y`` points to the little finger), and fingertips in palm coordinates are ``(x, -y, z)`` of the
  right hand's at equal joint values.
"""

from __future__ import annotations

import mujoco
import numpy as np

from server.robots.description import HandDescription, PalmFrame, matrix_to_quat, quat_to_matrix

S = np.diag([1.0, -1.0, 1.0])


def mirror_hand(desc: HandDescription) -> HandDescription:
    """The left variant ``<name>_left`` of a right hand (or the right variant of a left one): same joints, mirrored model."""
    if desc.mirrored_from:
        raise ValueError(f"{desc.name} is already a mirrored variant of {desc.mirrored_from}")
    pos, quat = mirror_pose_local(desc.palm.pos, desc.palm.quat_wxyz)
    other = "left" if desc.handedness == "right" else "right"
    return desc.with_changes(
        name=f"{desc.name}_{other}",
        handedness=other,
        palm=PalmFrame(desc.palm.body, pos, quat),
        mirrored_from=desc.name,
        warnings=tuple(desc.warnings),
    )


def mirror_pose_local(pos: np.ndarray, quat_wxyz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Conjugate a local pose by ``S = diag(1,-1,1)``: ``(S p, S R S)``; an involution."""
    return S @ np.asarray(pos, float), _mirror_quat(np.asarray(quat_wxyz, float))


def mirror_spec_across_palm(spec, palm_point: np.ndarray, palm_normal: np.ndarray) -> None:
    """Mirror a spec in place across the plane through ``palm_point`` with normal ``palm_normal`` (world frame)."""
    def orient(el, alt_attr: str = "alt", quat_attr: str = "quat") -> None:
        alt = getattr(el, alt_attr)
        q = np.asarray(getattr(el, quat_attr), float)
        if alt.type != mujoco.mjtOrientation.mjORIENTATION_QUAT:
            q = np.asarray(
                mujoco.MjSpec.resolve_orientation(spec.compiler.degree, spec.compiler.eulerseq, alt)
            )
            alt.type = mujoco.mjtOrientation.mjORIENTATION_QUAT
        setattr(el, quat_attr, _mirror_quat(q))

    def fromto(el) -> None:
        ft = np.asarray(el.fromto, float)
        if np.all(np.isfinite(ft)):
            el.fromto = np.concatenate([S @ ft[:3], S @ ft[3:]])

    for body in spec.bodies:
        if body.name == "world":
            continue
        body.pos = S @ np.asarray(body.pos)
        orient(body)
        body.ipos = S @ np.asarray(body.ipos)
        orient(body, "ialt", "iquat")
        fi = np.asarray(body.fullinertia, float)
        if np.all(np.isfinite(fi)):  # (ixx, iyy, izz, ixy, ixz, iyz) -> S I S
            body.fullinertia = [fi[0], fi[1], fi[2], -fi[3], fi[4], -fi[5]]
    for frame in spec.frames:
        frame.pos = S @ np.asarray(frame.pos)
        orient(frame)
    for geom in spec.geoms:
        geom.pos = S @ np.asarray(geom.pos)
        orient(geom)
        fromto(geom)
    for site in spec.sites:
        site.pos = S @ np.asarray(site.pos)
        orient(site)
        fromto(site)
    for cam in spec.cameras:
        cam.pos = S @ np.asarray(cam.pos)
        orient(cam)
    for light in spec.lights:
        light.pos = S @ np.asarray(light.pos)
        light.dir = S @ np.asarray(light.dir)
    for joint in spec.joints:
        joint.pos = S @ np.asarray(joint.pos)
        axis = S @ np.asarray(joint.axis)
        joint.axis = -axis if joint.type == mujoco.mjtJoint.mjJNT_HINGE else axis
    for mesh in spec.meshes:
        scale = np.asarray(mesh.scale, float).copy()
        scale[1] = -scale[1]
        mesh.scale = scale
    for eq in spec.equalities:
        if eq.type == mujoco.mjtEq.mjEQ_CONNECT:
            data = np.asarray(eq.data, float).copy()
            data[0:3] = S @ data[0:3]
            data[3:6] = S @ data[3:6]
            eq.data = data

    # rigid motion G = M_plane @ S applied to the top-level elements
    n = np.asarray(palm_normal, float)
    n = n / np.linalg.norm(n)
    Sp = np.eye(3) - 2.0 * np.outer(n, n)
    RG = Sp @ S
    tG = 2.0 * n * float(n @ np.asarray(palm_point, float))
    world = spec.worldbody
    top = list(world.bodies) + list(world.geoms) + list(world.sites) + list(world.frames)
    for el in top:
        R = quat_to_matrix(np.asarray(el.quat, float))
        el.quat = matrix_to_quat(RG @ R)
        el.pos = RG @ np.asarray(el.pos, float) + tG


def _mirror_quat(q: np.ndarray) -> np.ndarray:
    return np.array([q[0], -q[1], q[2], -q[3]])
