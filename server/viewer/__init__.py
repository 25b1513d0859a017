"""The studio's 3-D viewer (viser): the robot hand and object drawn from the MuJoCo state that the force-closure
check used, the live force-closure indicator, capture / accept / reject and the reviewer mode.

``ufg serve`` calls :func:`start_viewer` from its lifespan; viser serves its own port (``settings.viewer_port``,
127.0.0.1 by default; the next free one if that is busy). Guide: ``docs/studio.md``.

>>> viewer = start_viewer(app.state, settings)     # app.state.viewer, app.state.viewer_url
>>> view = SceneView(viser_server.scene, scene.model)  # draw any scene; view.show_state(sim_state)
"""

from server.viewer.client import ViewerClient
from server.viewer.indicator import StreamStats, functional_text, indicator_color, indicator_text
from server.viewer.scene_view import SceneView, skeleton_in_sim_world
from server.viewer.service import StudioViewer, start_viewer
from server.viewer.stored import stored_grasp_qpos, stored_grasp_scene

__all__ = [
    "SceneView",
    "StreamStats",
    "StudioViewer",
    "ViewerClient",
    "functional_text",
    "indicator_color",
    "indicator_text",
    "skeleton_in_sim_world",
    "start_viewer",
    "stored_grasp_qpos",
    "stored_grasp_scene",
]
