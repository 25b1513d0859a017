"""MuJoCo simulation core: scene (hand on six virtual base joints + object + table), session stepping, hand-object
contacts, the lift test and scripted grasps.

>>> from server.sim import build_scene, SimSession, lift_test
>>> scene = build_scene("inspire", "bottle_small")
>>> session = SimSession(scene)
>>> state = session.step(palm_R, palm_T, u)
>>> contacts = session.contacts()
>>> result = lift_test(scene, state)
"""

from server.sim import fk as fk  # registers the hand kinematics the retargeter measures joint roles with
from server.sim.capture import record_from_state, restore_record
from server.sim.contacts import (
    Contact,
    contact_arrays,
    fingers_in_contact,
    hand_object_contacts,
    max_penetration,
)
from server.sim.grasps import (
    GRASP_TABLE,
    approach_pose,
    execute_grasp,
    find_power_grasp,
    judge,
    power_grasp,
)
from server.sim.lift import LiftParams, LiftResult, hand_reach, lift_test, lift_tests
from server.sim.scene import Scene, SceneError, build_scene
from server.sim.session import SimInputError, SimSession, SimState

__all__ = [
    "GRASP_TABLE",
    "Contact",
    "LiftParams",
    "LiftResult",
    "Scene",
    "SceneError",
    "SimInputError",
    "SimSession",
    "SimState",
    "approach_pose",
    "build_scene",
    "contact_arrays",
    "execute_grasp",
    "find_power_grasp",
    "fingers_in_contact",
    "hand_object_contacts",
    "hand_reach",
    "judge",
    "lift_test",
    "lift_tests",
    "max_penetration",
    "power_grasp",
    "record_from_state",
    "restore_record",
]
