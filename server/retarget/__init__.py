"""Retargeting: human joint angles -> robot joint angles (JAM) -> actuator commands (RTJ).

The UniFucGrasp per-frame path after K2J::

    theta_RH = clip(W theta_HH + b, joint limits)     # JAM, block-sparse per finger   (mapping.JointMapping)
    u        = clip(J+ theta_RH, actuator ranges)     # RTJ, J: joints = J @ actuators (actuation.Actuation)

``Retargeter(desc)`` runs K2J -> JAM -> RTJ for one frame or a batch. ``fit_calibration`` fits the JAM blocks from
paired postures (``read_samples``), ``auto_calibrate`` from fingertip geometry with no person (``server.retarget.auto``);
calibrations are versioned files with one active per hand; ``fidelity`` measures fingertip geometry against the human. Pure numpy/scipy:
``server.sim.fk`` (MuJoCo fingertip FK for the fingertip-consistency term, joint roles) lives in the sim layer and is passed in.
"""

from server.retarget.actuation import Actuation
from server.retarget.auto import (
    AutoOptions,
    AutoReport,
    ThumbCannotOpposeError,
    auto_calibrate,
    options_for,
)
from server.retarget.calibration import (
    Calibration,
    FingerFit,
    activate_calibration,
    active_calibration,
    active_version,
    check_calibration,
    evaluate_calibration,
    fit_calibration,
    list_calibrations,
    load_calibration,
    save_calibration,
)
from server.retarget.errors import CalibrationNotFoundError, HandednessMismatchError, RetargetError
from server.retarget.fidelity import Fidelity, fidelity, human_tips
from server.retarget.mapping import FINGERS, FingerBlock, JointMapping, JointRole, default_mapping
from server.retarget.refine import FingertipRefiner, pinch_closure
from server.retarget.retargeter import Retargeter, RetargetResult
from server.retarget.samples import CalibrationSamples, SamplesError, read_samples

__all__ = [
    "FINGERS",
    "Actuation",
    "AutoOptions",
    "AutoReport",
    "Calibration",
    "CalibrationNotFoundError",
    "CalibrationSamples",
    "Fidelity",
    "FingerBlock",
    "FingerFit",
    "FingertipRefiner",
    "HandednessMismatchError",
    "JointMapping",
    "JointRole",
    "RetargetError",
    "RetargetResult",
    "Retargeter",
    "SamplesError",
    "ThumbCannotOpposeError",
    "activate_calibration",
    "active_calibration",
    "active_version",
    "auto_calibrate",
    "check_calibration",
    "default_mapping",
    "evaluate_calibration",
    "fidelity",
    "fit_calibration",
    "human_tips",
    "list_calibrations",
    "load_calibration",
    "options_for",
    "pinch_closure",
    "read_samples",
    "save_calibration",
]
