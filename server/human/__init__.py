"""The human hand: keypoints, K2J (keypoints -> the paper's 20 joint angles + palm pose), the biomimetic hand model
(FK, its inverse) and the joint angle error E. Pure numpy: no MuJoCo, FastAPI or database here.

Public API::

    validate_keypoints(kp) -> (T, 21, 3)            KeypointError(code=shape|nan|bone_length|degenerate_palm|zero_bone)
    k2j(kp, handedness) -> K2JResult                 angles (T, 20) rad, palm_R, palm_T, palm_size, mirrored
    k2j_frames(kp, handedness) -> (K2JResult, valid_index, errors)
    forward_kinematics(angles, palm_R, palm_T, palm_size) -> (T, 21, 3); fingertips(...) -> (T, 5, 3)
    joint_angle_error(pred, true) -> float           the paper's E (RMS, radians)
    read_keypoints(path) -> KeypointRecording        .npy, our JSON, MediaPipe Tasks JSON
    guess_handedness(kp) -> "right" | "left"          from geometry (MediaPipe labels are unreliable)
    HUMAN_JOINT_NAMES, ANATOMICAL_RANGES, sample_angles(n, rng)

See ``docs/human.md`` for the definitions (palm frame, angles, ranges, file formats).
"""

from server.human.k2j import (
    ANATOMICAL_RANGES,
    HUMAN_JOINT_NAMES,
    K2JResult,
    k2j,
    k2j_frames,
    rotation_to_quat_wxyz,
)
from server.human.keypoints import (
    KEYPOINT_NAMES,
    KeypointError,
    guess_handedness,
    handedness_score,
    mirror_keypoints,
    palm_frame,
    validate_keypoints,
)
from server.human.metrics import joint_angle_error, per_joint_error
from server.human.model import fingertips, forward_kinematics, random_rotations, sample_angles

__all__ = [
    "ANATOMICAL_RANGES",
    "HUMAN_JOINT_NAMES",
    "KEYPOINT_NAMES",
    "K2JResult",
    "KeypointError",
    "fingertips",
    "forward_kinematics",
    "guess_handedness",
    "handedness_score",
    "joint_angle_error",
    "k2j",
    "k2j_frames",
    "mirror_keypoints",
    "palm_frame",
    "per_joint_error",
    "random_rotations",
    "rotation_to_quat_wxyz",
    "sample_angles",
    "validate_keypoints",
]
