"""Draw one simulation scene (robot hand on its six virtual base joints + object) into a viser scene.

One :class:`SceneView` per browser client. It owns the scene nodes under ``prefix``:

- ``{prefix}/bodies/b<id>``: one frame per MuJoCo body that carries geoms, posed from the simulation state
  (``data.xpos`` / ``data.xquat``, world frame, metres); under it ``g<geom id>``, every geom of that body as a
  triangle mesh in its fixed geom-in-body pose (:mod:`server.viewer.geometry`). The object is drawn from the
  compiled ``model.mesh_vert`` / ``mesh_face``, so it sits where MuJoCo (re-centred meshes) has it.
- ``{prefix}/contacts/*``: contact points (world), normals into the object and, when toggled, the friction cones
  of the force-closure check (the paper's 6-ray linearised cones, half-angle ``arctan(mu)``), drawn opening out of
  the object from each contact. A contact on one of the object's functional parts (trigger, handle, ...) is drawn
  green, the others yellow: the annotator sees which fingers are on the part.
- ``{prefix}/human``: the human keypoint skeleton (MediaPipe 21-point order), placed rigidly so the human palm
  frame coincides with the robot palm's target (the pose the six base joints track).

:meth:`SceneView.show_body_poses` takes ``data.xpos`` / ``data.xquat`` copied right after a frame's step: the
kinematics MuJoCo computed the contacts from, so the force-closure check of that frame and the picture agree
exactly. (After ``mj_step`` the kinematics in ``MjData`` belong to the start of the last timestep, one timestep
before ``data.qpos``: drawing from ``qpos`` would be one timestep off.) :meth:`SceneView.show_qpos` runs forward
kinematics on a stored ``qpos`` (the reviewer mode).

Public: :class:`SceneView`, :func:`skeleton_in_sim_world`, :data:`HAND_BONES`.
"""

from __future__ import annotations

import contextlib
from typing import TYPE_CHECKING, Any, cast

import mujoco
import numpy as np

from server.grasp.cones import friction_cone_forces
from server.viewer.geometry import GeomMesh, geom_meshes

if TYPE_CHECKING:  # viser costs ~0.5-1.4 s to import: only a process that starts the viewer pays it
    import viser

    from server.sim.session import SimState

#: MediaPipe hand bones (index pairs into the 21 keypoints).
HAND_BONES = np.array(
    [
        (0, 1), (1, 2), (2, 3), (3, 4),
        (0, 5), (5, 6), (6, 7), (7, 8),
        (5, 9), (9, 10), (10, 11), (11, 12),
        (9, 13), (13, 14), (14, 15), (15, 16),
        (13, 17), (0, 17), (17, 18), (18, 19), (19, 20),
    ],
    dtype=int,
)  # fmt: skip

HAND_COLOR = (200, 205, 215)
OBJECT_COLOR = (235, 150, 60)
CONTACT_COLOR = (250, 220, 30)
#: A contact on a functional part: the green of the part boxes, brighter.
ON_PART_COLOR = (40, 230, 120)
CONE_COLOR = (60, 200, 240)
SKELETON_COLOR = (220, 60, 200)
PART_COLOR = (40, 170, 110)
PART_OPACITY = 0.3
CONE_LENGTH_M = 0.012
#: Shadow maps double the browser's rendering work for little help in judging a grasp: off.
SHADOWS = False
NORMAL_LENGTH_M = 0.015


def skeleton_in_sim_world(
    keypoints: np.ndarray, human_palm_R: np.ndarray, human_palm_T: np.ndarray, palm_R: np.ndarray, palm_T: np.ndarray
) -> np.ndarray:
    """Human keypoints ``(21,3)`` (keypoint frame, metres) -> sim world, by the rigid motion taking the human palm
    frame ``(human_palm_R, human_palm_T)`` (K2J's palm frame) onto the robot palm target ``(palm_R, palm_T)``."""
    kp = np.asarray(keypoints, dtype=float).reshape(21, 3)
    local = (kp - np.asarray(human_palm_T, dtype=float)) @ np.asarray(human_palm_R, dtype=float)
    return local @ np.asarray(palm_R, dtype=float).T + np.asarray(palm_T, dtype=float)


def cone_segments(points: np.ndarray, normals: np.ndarray, mu: float, rays: int, length: float) -> np.ndarray:
    """Line segments ``(n*rays, 2, 3)`` of the linearised friction cones: from each contact point outwards along
    minus each edge force direction (forces push into the object, so the cone opens out of it)."""
    pts = np.asarray(points, dtype=float).reshape(-1, 3)
    if len(pts) == 0:
        return np.zeros((0, 2, 3))
    edges = friction_cone_forces(np.asarray(normals, dtype=float).reshape(-1, 3), mu, rays)  # (n, rays, 3)
    start = np.repeat(pts[:, None, :], edges.shape[1], axis=1)
    end = start - length * edges
    return np.stack([start, end], axis=2).reshape(-1, 2, 3)


class SceneView:
    """The drawing of one scene's model in one viser scene (``client.scene`` or ``server.scene``).

    ``model`` is the compiled ``MjModel`` of the scene; ``hand_geom_mask`` / ``object_geom_mask`` (bool, per geom)
    pick colours (from ``server.sim.Scene``); geoms in MuJoCo group 3 of the hand (collision copies of a visual
    mesh) start hidden when the hand also has visual geoms. All poses world frame, metres, quaternions wxyz.
    """

    def __init__(
        self,
        scene_api: viser.SceneApi,
        model: mujoco.MjModel,
        prefix: str = "/studio",
        hand_geom_mask: np.ndarray | None = None,
        object_geom_mask: np.ndarray | None = None,
    ) -> None:
        self.api = scene_api
        self.model = model
        self.prefix = prefix.rstrip("/")
        self.data = mujoco.MjData(model)
        n = model.ngeom
        self.hand_mask = np.zeros(n, bool) if hand_geom_mask is None else np.asarray(hand_geom_mask, bool)
        self.object_mask = np.zeros(n, bool) if object_geom_mask is None else np.asarray(object_geom_mask, bool)
        self.meshes: list[GeomMesh] = geom_meshes(model)
        self.body_ids = np.array(sorted({m.body_id for m in self.meshes if m.body_id != 0}), dtype=int)
        self.body_nodes: dict[int, Any] = {}
        self.geom_nodes: dict[int, Any] = {}
        self._collision_geoms: list[int] = []
        self._contacts_visible = True
        self._cones_visible = True
        self._skeleton_visible = True
        self._parts_visible = True
        self.part_nodes: dict[str, tuple[Any, Any]] = {}  # name -> (box, label)
        self._build()
        self._sent = (np.full((len(self.body_ids), 3), np.nan), np.full((len(self.body_ids), 4), np.nan))
        self._contacts_sent: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        self.frames_shown = 0

    # -- construction ---------------------------------------------------------------------------------------------
    def _color(self, mesh: GeomMesh) -> tuple[tuple[int, int, int], float]:
        if self.object_mask[mesh.geom_id]:
            return OBJECT_COLOR, 1.0
        if self.hand_mask[mesh.geom_id]:
            return HAND_COLOR, 1.0
        rgb = cast(tuple[int, int, int], tuple(round(255 * float(c)) for c in mesh.rgba[:3]))  # rgba: 4 values
        return rgb, float(max(mesh.rgba[3], 0.3))

    def _build(self) -> None:
        hand_groups = {m.group for m in self.meshes if self.hand_mask[m.geom_id]}
        hide_hand_collision = bool(hand_groups - {3}) and 3 in hand_groups
        for b in self.body_ids:
            self.body_nodes[int(b)] = self.api.add_frame(f"{self.prefix}/bodies/b{b}", show_axes=False)
        for mesh in self.meshes:
            parent = f"{self.prefix}/bodies/b{mesh.body_id}" if mesh.body_id != 0 else f"{self.prefix}/world"
            color, opacity = self._color(mesh)
            hidden = hide_hand_collision and self.hand_mask[mesh.geom_id] and mesh.group == 3
            node = self.api.add_mesh_simple(
                f"{parent}/g{mesh.geom_id}",
                vertices=mesh.vertices.astype(np.float32),
                faces=mesh.faces.astype(np.uint32),
                color=color,
                opacity=None if opacity >= 1.0 else opacity,
                position=tuple(mesh.pos),
                wxyz=tuple(mesh.quat_wxyz),
                visible=not hidden,
                cast_shadow=SHADOWS,
                receive_shadow=SHADOWS,
            )
            if hidden:
                self._collision_geoms.append(mesh.geom_id)
            self.geom_nodes[mesh.geom_id] = node
        empty = np.zeros((0, 3), np.float32)
        self.contact_points = self.api.add_point_cloud(
            f"{self.prefix}/contacts/points", points=empty, colors=CONTACT_COLOR, point_size=0.006,
            point_shape="circle",
        )
        self.contact_normals = self.api.add_line_segments(
            f"{self.prefix}/contacts/normals", points=np.zeros((0, 2, 3), np.float32), colors=CONTACT_COLOR,
            thickness=2.0, thickness_units="screen",
        )
        self.contact_cones = self.api.add_line_segments(
            f"{self.prefix}/contacts/cones", points=np.zeros((0, 2, 3), np.float32), colors=CONE_COLOR,
            thickness=1.5, thickness_units="screen",
        )
        self.skeleton_lines = self.api.add_line_segments(
            f"{self.prefix}/human/bones", points=np.zeros((0, 2, 3), np.float32), colors=SKELETON_COLOR,
            thickness=2.5, thickness_units="screen",
        )
        self.skeleton_points = self.api.add_point_cloud(
            f"{self.prefix}/human/joints", points=empty, colors=SKELETON_COLOR, point_size=0.005,
            point_shape="circle",
        )

    # -- state -> nodes -------------------------------------------------------------------------------------------
    def show_qpos(self, qpos: np.ndarray) -> None:
        """Pose every body from a full MuJoCo ``qpos`` (forward kinematics on the view's own ``MjData``)."""
        q = np.asarray(qpos, dtype=float).reshape(-1)
        if q.shape[0] != self.model.nq:
            raise ValueError(f"qpos has {q.shape[0]} values, the model has nq = {self.model.nq}")
        self.data.qpos[:] = q
        mujoco.mj_kinematics(self.model, self.data)
        self.show_body_poses(self.data.xpos[self.body_ids], self.data.xquat[self.body_ids])

    def show_body_poses(self, pos: np.ndarray, quat_wxyz: np.ndarray) -> None:
        """Pose the body nodes (``body_ids`` order) from world poses ``pos (k,3)`` metres / ``quat_wxyz (k,4)``:
        ``data.xpos`` / ``data.xquat`` of the simulation step whose contacts were judged."""
        pos, quat = np.asarray(pos, dtype=float), np.asarray(quat_wxyz, dtype=float)
        sent_pos, sent_quat = self._sent
        # only bodies that moved are sent (a held object or a still palm costs nothing)
        moved = ~(np.all(np.abs(pos - sent_pos) < 1e-7, axis=1) & np.all(np.abs(quat - sent_quat) < 1e-7, axis=1))
        for i in np.flatnonzero(moved):
            node = self.body_nodes[int(self.body_ids[i])]
            node.position = tuple(float(x) for x in pos[i])
            node.wxyz = tuple(float(x) for x in quat[i])
        self._sent = (pos.copy(), quat.copy())
        self.frames_shown += 1

    def show_state(self, state: SimState) -> None:
        """Pose the scene from a ``server.sim.SimState`` (its ``qpos``)."""
        self.show_qpos(state.qpos)

    def body_pose(self, body_id: int) -> tuple[np.ndarray, np.ndarray]:
        """The pose last sent for a body node: ``(position (3,), wxyz (4,))``, copies (viser updates its own arrays
        in place when the node moves)."""
        node = self.body_nodes[int(body_id)]
        return np.array(node.position, dtype=float), np.array(node.wxyz, dtype=float)

    def show_contacts(
        self, points: np.ndarray, normals: np.ndarray, mu: float = 0.5, rays: int = 6, on_part: Any = None
    ) -> None:
        """Contacts in the world (metres), normals into the object; cones as the force-closure check builds them.
        ``on_part`` (k,) bools: the contacts on a functional part, drawn in :data:`ON_PART_COLOR` (None: none)."""
        pts = np.asarray(points, dtype=float).reshape(-1, 3)
        nrm = np.asarray(normals, dtype=float).reshape(-1, 3)
        mask = np.zeros(len(pts), bool) if on_part is None else np.asarray(on_part, dtype=bool).reshape(-1)
        if mask.shape != (len(pts),):
            raise ValueError(f"on_part needs one flag per contact ({len(pts)}), got {mask.shape}")
        last = self._contacts_sent
        if last is not None and last[0].shape == pts.shape and np.allclose(last[0], pts, atol=1e-7) \
                and np.allclose(last[1], nrm, atol=1e-7) and np.array_equal(last[2], mask):
            return
        self._contacts_sent = (pts.copy(), nrm.copy(), mask.copy())
        colors = np.where(mask[:, None], np.array(ON_PART_COLOR, np.uint8), np.array(CONTACT_COLOR, np.uint8))
        self.contact_points.points = pts.astype(np.float32)
        self.contact_points.colors = colors.astype(np.uint8).reshape(-1, 3)
        segs = np.stack([pts, pts - NORMAL_LENGTH_M * nrm], axis=1) if len(pts) else np.zeros((0, 2, 3))
        self.contact_normals.points = segs.astype(np.float32)
        self.contact_normals.colors = np.repeat(colors[:, None, :], 2, axis=1).astype(np.uint8).reshape(-1, 2, 3)
        self.contact_cones.points = cone_segments(pts, nrm, mu, rays, CONE_LENGTH_M).astype(np.float32)

    def show_skeleton(self, keypoints_world: np.ndarray | None) -> None:
        """The human skeleton from keypoints ``(21,3)`` already in the sim world; ``None`` clears it."""
        if keypoints_world is None:
            self.skeleton_lines.points = np.zeros((0, 2, 3), np.float32)
            self.skeleton_points.points = np.zeros((0, 3), np.float32)
            return
        kp = np.asarray(keypoints_world, dtype=float).reshape(21, 3)
        self.skeleton_lines.points = kp[HAND_BONES].astype(np.float32)
        self.skeleton_points.points = kp.astype(np.float32)

    def show_parts(self, body_id: int, parts: dict[str, Any]) -> None:
        """Draw functional parts (``server.objects.FunctionalRegion`` boxes, in ``body_id``'s frame: the object's)
        as translucent green boxes with their names, children of that body's node so they move with the object;
        replaces the parts drawn before."""
        self._remove_parts()
        parent = f"{self.prefix}/bodies/b{body_id}" if int(body_id) in self.body_nodes else f"{self.prefix}/world"
        for name, region in parts.items():
            half = np.asarray(region.half_extents, dtype=float)
            path = f"{parent}/parts/{name}"
            box = self.api.add_box(
                path, color=PART_COLOR, dimensions=tuple(2.0 * half), opacity=PART_OPACITY,
                position=tuple(np.asarray(region.center, dtype=float)), cast_shadow=False, receive_shadow=False,
                visible=self._parts_visible,
            )
            label = self.api.add_label(f"{path}/name", name, position=(0.0, 0.0, float(half[2])),
                                       visible=self._parts_visible, anchor="bottom-center")
            self.part_nodes[name] = (box, label)

    def _remove_parts(self) -> None:
        for box, label in self.part_nodes.values():
            for node in (label, box):
                with contextlib.suppress(Exception):  # the client may be gone already
                    node.remove()
        self.part_nodes.clear()

    # -- toggles --------------------------------------------------------------------------------------------------
    def set_parts_visible(self, visible: bool) -> None:
        self._parts_visible = bool(visible)
        for box, label in self.part_nodes.values():
            box.visible = label.visible = self._parts_visible

    def set_contacts_visible(self, visible: bool) -> None:
        self._contacts_visible = bool(visible)
        self.contact_points.visible = self._contacts_visible
        self.contact_normals.visible = self._contacts_visible
        self.contact_cones.visible = self._contacts_visible and self._cones_visible

    def set_cones_visible(self, visible: bool) -> None:
        self._cones_visible = bool(visible)
        self.contact_cones.visible = self._contacts_visible and self._cones_visible

    def set_skeleton_visible(self, visible: bool) -> None:
        self._skeleton_visible = bool(visible)
        self.skeleton_lines.visible = self._skeleton_visible
        self.skeleton_points.visible = self._skeleton_visible

    def set_collision_visible(self, visible: bool) -> None:
        for g in self._collision_geoms:
            self.geom_nodes[g].visible = bool(visible)

    # -- camera ---------------------------------------------------------------------------------------------------
    def framing(self, object_bounds: np.ndarray, palm_pos: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """A camera ``(position, look_at)`` (world, metres) that frames the object's box ``(2,3)`` and the palm:
        looking at their common centre from above and from the hand's side, turned 60 degrees about the vertical
        so hand, object and the contacts between them are all in view, far enough for everything to fit."""
        lo, hi = np.asarray(object_bounds, dtype=float)
        pts = [lo, hi]
        side = np.array([1.0, -1.2, 0.0])
        if palm_pos is not None:
            palm = np.asarray(palm_pos, dtype=float)
            pts.append(palm)
            away = palm - 0.5 * (lo + hi)
            away[2] = 0.0
            if np.linalg.norm(away) > 1e-3:
                c, s = np.cos(np.radians(60)), np.sin(np.radians(60))
                side = np.array([c * away[0] - s * away[1], s * away[0] + c * away[1], 0.0])
        cloud = np.array(pts)
        centre = 0.5 * (cloud.min(0) + cloud.max(0))
        radius = max(0.5 * float(np.linalg.norm(cloud.max(0) - cloud.min(0))), 0.05)
        side /= np.linalg.norm(side)
        direction = side + np.array([0.0, 0.0, 0.7])
        direction /= np.linalg.norm(direction)
        return centre + 2.6 * radius * direction, centre

    def remove(self) -> None:
        """Remove every node of this view."""
        self._remove_parts()
        nodes = [*self.geom_nodes.values(), *self.body_nodes.values(), self.contact_points, self.contact_normals,
                 self.contact_cones, self.skeleton_lines, self.skeleton_points]
        for node in nodes:
            with contextlib.suppress(Exception):  # the client may be gone already
                node.remove()
        self.geom_nodes.clear()
        self.body_nodes.clear()
