"""Retargeting: human joint angles -> robot joint angles (JAM) -> actuator commands (RTJ).

The UniFucGrasp per-frame path after K2J::

    theta_RH = clip(W theta_HH + b, joint limits)     # JAM, block-sparse per finger   (mapping.JointMapping)
    u        = clip(J+ theta_RH, actuator ranges)     # RTJ, J: joints = J @ actuators (actuation.Actuation)

``Retargeter(desc)`` runs K2J -> JAM -> RTJ for one frame or a batch. ``fit_calibration`` fits the JAM blocks from
paired postures (``read_samples``); calibrations are versioned files with one active per hand. Pure numpy/scipy:
``server.retarget.robot_fk`` (MuJoCo fingertip FK for the fingertip-consistency term) is imported only when asked for.
"""

from server.retarget.actuation import Actuation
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
from server.retarget.mapping import FINGERS, FingerBlock, JointMapping, JointRole, default_mapping
from server.retarget.retargeter import Retargeter, RetargetResult
from server.retarget.samples import CalibrationSamples, SamplesError, read_samples

__all__ = [
    "FINGERS",
    "Actuation",
    "Calibration",
    "CalibrationNotFoundError",
    "CalibrationSamples",
    "FingerBlock",
    "FingerFit",
    "HandednessMismatchError",
    "JointMapping",
    "JointRole",
    "RetargetError",
    "RetargetResult",
    "Retargeter",
    "SamplesError",
    "activate_calibration",
    "active_calibration",
    "active_version",
    "check_calibration",
    "default_mapping",
    "evaluate_calibration",
    "fit_calibration",
    "list_calibrations",
    "load_calibration",
    "read_samples",
    "save_calibration",
]
