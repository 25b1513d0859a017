"""Metrics on human joint angles: the paper's joint angle error E."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray


def joint_angle_error(pred: np.ndarray, true: np.ndarray) -> float:
    """The paper's E: root mean square of ``pred - true`` over all joints and samples, radians.

    ``pred`` and ``true`` are ``(..., 20)`` (or any equal shape) in radians; differences are wrapped to
    ``(-pi, pi]`` so angles that differ by a full turn count as equal. Raises ``ValueError`` on mismatched shapes or
    an empty input.
    """
    p = np.asarray(pred, dtype=np.float64)
    t = np.asarray(true, dtype=np.float64)
    if p.shape != t.shape:
        raise ValueError(f"pred and true must have the same shape, got {p.shape} and {t.shape}")
    if p.size == 0:
        raise ValueError("joint_angle_error of an empty array")
    d = (p - t + np.pi) % (2.0 * np.pi) - np.pi
    return float(np.sqrt(np.mean(d * d)))


def per_joint_error(pred: np.ndarray, true: np.ndarray) -> np.ndarray:
    """RMS error per joint (last axis), radians: ``(20,)`` for ``(T, 20)`` inputs."""
    p = np.asarray(pred, dtype=np.float64)
    t = np.asarray(true, dtype=np.float64)
    if p.shape != t.shape:
        raise ValueError(f"pred and true must have the same shape, got {p.shape} and {t.shape}")
    d = (p - t + np.pi) % (2.0 * np.pi) - np.pi
    rms: NDArray[np.float64] = np.sqrt(np.mean(d.reshape(-1, p.shape[-1]) ** 2, axis=0))
    return rms


__all__ = ["joint_angle_error", "per_joint_error"]
