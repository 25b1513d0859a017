"""Robot hands: descriptions (``hand.toml`` + MJCF/URDF), loading and validation, import, mounting, mirroring.

A hand is data: ``assets/hands/<name>/hand.toml`` (bundled) or ``settings.hand_store/<name>/`` (imported), see
``docs/hands.md``. The public API::

    desc = load_hand("shadow")            # HandDescription (validated); "shadow_left" is the mirrored variant
    model = compile_hand(desc)            # mujoco.MjModel, meshes resolved
    spec = hand_spec(desc)                # a fresh mujoco.MjSpec to build scenes from
    mounted = mount_on_base(desc)         # the paper's six virtual links: base_x/y/z + base_rx/ry/rz servos
    q6 = mounted.base_targets(palm_R, palm_T)
    left = mirror_hand(desc)              # HandDescription of the left variant
    J = coupling_from_model(model, desc)  # RTJ's J from tendons / equalities / mimic joints
    result = import_hand("robot.urdf")    # writes settings.hand_store/<name>/ atomically
"""

from server.robots.base_pose import (
    BASE_ACTUATOR_NAMES,
    BASE_JOINT_NAMES,
    base_joints_to_pose,
    pose_to_base_joints,
)
from server.robots.coupling import coupling_from_model
from server.robots.description import (
    FINGER_NAMES,
    FingerSpec,
    GeneratedActuators,
    HandDescription,
    MappingBlock,
    PalmFrame,
)
from server.robots.errors import (
    HandExistsError,
    HandFormatError,
    HandModelError,
    HandNotFoundError,
    HandValidationError,
    ImportRejectedError,
    MeshNotFoundError,
)
from server.robots.loader import list_hands, load_hand
from server.robots.mirror import mirror_hand
from server.robots.model import compile_hand, hand_spec, palm_pose_in_world
from server.robots.mount import MountedHand, mount_on_base
from server.robots.validate import check_hand, fingertip_positions, validate_description


def import_hand(*args, **kwargs):
    """See :func:`server.robots.importer.import_hand` (imported lazily: it pulls in zip/trimesh handling)."""
    from server.robots.importer import import_hand as _import_hand

    return _import_hand(*args, **kwargs)


__all__ = [
    "BASE_ACTUATOR_NAMES",
    "BASE_JOINT_NAMES",
    "FINGER_NAMES",
    "FingerSpec",
    "GeneratedActuators",
    "HandDescription",
    "HandExistsError",
    "HandFormatError",
    "HandModelError",
    "HandNotFoundError",
    "HandValidationError",
    "ImportRejectedError",
    "MappingBlock",
    "MeshNotFoundError",
    "MountedHand",
    "PalmFrame",
    "base_joints_to_pose",
    "check_hand",
    "compile_hand",
    "coupling_from_model",
    "fingertip_positions",
    "hand_spec",
    "import_hand",
    "list_hands",
    "load_hand",
    "mirror_hand",
    "mount_on_base",
    "palm_pose_in_world",
    "pose_to_base_joints",
    "validate_description",
]
