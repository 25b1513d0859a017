"""The columns of an exported training set, with units and frames (written into every manifest and Parquet schema).

Shapes use ``n`` = the hand's joints, ``m`` = its actuators, ``k`` = contacts of that grasp. The NPZ and JSONL files
use the same names (NPZ stores ragged contacts as one ``(sum k, 10)`` array plus ``contact_offsets``).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass


@dataclass(frozen=True)
class Column:
    name: str
    dtype: str
    shape: str
    unit: str
    description: str


COLUMNS: tuple[Column, ...] = (
    Column("grasp_id", "int64", "()", "", "database id of the grasp"),
    Column("object", "string", "()", "", "object name (mesh: <category>/<object>.obj)"),
    Column("category", "string", "()", "", "object category; splits are made per category, by object"),
    Column("split", "string", "()", "", "train | test"),
    Column("object_scale", "float64", "()", "", "scale applied to the object mesh (mesh units are metres)"),
    Column("hand", "string", "()", "", "robot hand name"),
    Column("hand_version", "int64", "()", "", "hand description version ([hand].version)"),
    Column(
        "calibration_version", "int64", "()", "", "JAM/RTJ calibration version (0 = built-in default mapping)"
    ),
    Column(
        "pose_frame",
        "string",
        "()",
        "",
        "frame of the base pose: 'palm' = palm frame (x distal, z dorsal) "
        "in the object frame; imported data name their own frame",
    ),
    Column("base_pos", "float64", "(3,)", "m", "base (palm frame) position in the object frame"),
    Column(
        "base_quat_wxyz",
        "float64",
        "(4,)",
        "",
        "base orientation in the object frame, unit quaternion w,x,y,z",
    ),
    Column(
        "joint_values",
        "float64",
        "(n,)",
        "rad",
        "robot joint angles, order = manifest hands.<hand>.joint_names",
    ),
    Column(
        "actuator_values",
        "float64",
        "(m,)",
        "actuator units (rad for position actuators)",
        "RTJ actuator commands u, order = manifest hands.<hand>.actuator_names",
    ),
    Column(
        "human_keypoints", "float64", "(21, 3)", "m", "human hand keypoints, MediaPipe order; null if none"
    ),
    Column(
        "human_angles",
        "float64",
        "(20,)",
        "rad",
        "K2J human joint angles (thumb..little x [abd, flex1..3]); null if none",
    ),
    Column("handedness", "string", "()", "", "handedness of the human hand: right | left; null if none"),
    Column(
        "contacts",
        "float64",
        "(k, 10)",
        "m, unit, N",
        "per contact: pos xyz (m, object frame), normal xyz (unit, into the object), normal force (N), "
        "tangent force 1-2 (N), penetration (m)",
    ),
    Column("contact_bodies", "string", "(k,)", "", "robot body of each contact"),
    Column("contact_fingers", "string", "(k,)", "", "finger of each contact (empty if the palm)"),
    Column(
        "contact_parts",
        "string",
        "(k,)",
        "",
        "functional part of the object each contact lies on (trigger, handle, ...; empty if none or not labelled)",
    ),
    Column(
        "force_closure",
        "bool",
        "()",
        "",
        "force closure (6-ray friction cones, wrench hull); null if unknown",
    ),
    Column("epsilon", "float64", "()", "", "Ferrari-Canny epsilon (torques divided by torque_length)"),
    Column("torque_length", "float64", "()", "m", "characteristic length that normalises torques in epsilon"),
    Column("mu", "float64", "()", "", "friction coefficient used for force closure"),
    Column("rays", "int64", "()", "", "friction cone rays used for force closure"),
    Column("penetration", "float64", "()", "m", "maximum hand-object penetration depth"),
    Column("lift_passed", "bool", "()", "", "lift test passed; null if not run"),
    Column(
        "lift_translation_m",
        "float64",
        "()",
        "m",
        "object translation relative to the palm during the lift test",
    ),
    Column(
        "lift_rotation_deg",
        "float64",
        "()",
        "deg",
        "object rotation relative to the palm during the lift test",
    ),
    Column("lift_params", "json", "()", "", "lift-test parameters"),
    Column("disturbance_passed", "bool", "()", "", "disturbance test (six pushes) passed; null if not run"),
    Column("disturbance_translation_m", "float64", "()", "m",
           "largest object translation relative to the palm over the disturbance test's six pushes"),
    Column("disturbance_rotation_deg", "float64", "()", "deg",
           "largest object rotation relative to the palm over the disturbance test's six pushes"),
    Column("status", "string", "()", "", "pending | accepted | rejected | imported"),
    Column("source", "string", "()", "", "capture | generated | scripted | dexfuncgrasp | unifucgrasp | imported | model"),
    Column("annotator", "string", "()", "", "annotator user name"),
    Column("reviewer", "string", "()", "", "last reviewer user name"),
    Column(
        "created_at", "string", "()", "UTC", "capture time, ISO 8601 (a stored value, not the export time)"
    ),
    Column("reviewed_at", "string", "()", "UTC", "time of the last review, ISO 8601"),
    Column("meta", "json", "()", "", "free-form metadata stored with the grasp"),
)


def schema_json() -> list[dict]:
    return [asdict(c) for c in COLUMNS]
