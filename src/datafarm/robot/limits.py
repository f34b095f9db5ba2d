"""Franka Panda joint limits (Franka datasheet) and the DROID reset posture."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

NUM_ARM_JOINTS = 7


@dataclass(frozen=True)
class JointLimits:
    """Per-joint limits of the 7 arm joints, each an array of shape (7,).

    Units: rad, rad/s, rad/s^2, rad/s^3.
    """

    q_min: np.ndarray
    q_max: np.ndarray
    v_max: np.ndarray
    a_max: np.ndarray
    j_max: np.ndarray

    def __post_init__(self) -> None:
        for name in ("q_min", "q_max", "v_max", "a_max", "j_max"):
            value = np.asarray(getattr(self, name), dtype=np.float64)
            assert value.shape == (NUM_ARM_JOINTS,), name
            value.setflags(write=False)
            object.__setattr__(self, name, value)
        assert np.all(self.q_min < self.q_max)


LIMITS = JointLimits(
    q_min=np.array([-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973]),
    q_max=np.array([2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973]),
    v_max=np.array([2.175, 2.175, 2.175, 2.175, 2.61, 2.61, 2.61]),
    a_max=np.array([15.0, 7.5, 10.0, 12.5, 15.0, 20.0, 20.0]),
    j_max=np.array([7500.0, 3750.0, 5000.0, 6250.0, 7500.0, 10000.0, 10000.0]),
)

# DROID's reset posture, shape (7,).
HOME = np.array([0.0, -math.pi / 5, 0.0, -4 * math.pi / 5, 0.0, 3 * math.pi / 5, 0.0])
HOME.setflags(write=False)
