"""MuJoCo simulation core: scene (hand on six virtual base joints + object + table), session stepping, hand-object
contacts, the lift test and scripted grasps.

>>> from server.sim import build_scene, SimSession, lift_test
>>> scene = build_scene("inspire", "bottle_small")
>>> session = SimSession(scene)
>>> state = session.step(palm_R, palm_T, u)
>>> contacts = session.contacts()
>>> result = lift_test(scene, state)
"""

from server.sim.contacts import (
    Contact,
    contact_arrays,
    fingers_in_contact,
    hand_object_contacts,
    max_penetration,
)
from server.sim.lift import LiftParams, LiftResult, lift_test
from server.sim.scene import Scene, SceneError, build_scene
from server.sim.session import SimInputError, SimSession, SimState

__all__ = [
    "Contact",
    "LiftParams",
    "LiftResult",
    "Scene",
    "SceneError",
    "SimInputError",
    "SimSession",
    "SimState",
    "build_scene",
    "contact_arrays",
    "fingers_in_contact",
    "hand_object_contacts",
    "lift_test",
    "max_penetration",
]
