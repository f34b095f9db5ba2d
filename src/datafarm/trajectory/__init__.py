"""Timed joint trajectories: resampling to F = 15 Hz, encoder features, motion descriptors."""

from datafarm.trajectory.descriptors import (
    BAND_AND_SPECTRAL,
    DESCRIPTOR_GROUPS,
    DESCRIPTOR_NAMES,
    descriptors,
    descriptors_batch,
    ldlj,
    sparc,
)
from datafarm.trajectory.features import (
    ChannelStats,
    derivative_matrix,
    derivatives,
    feature_operator,
    joint_features,
    joint_features_np,
)
from datafarm.trajectory.resample import resample_episode, resample_uniform

__all__ = [
    "BAND_AND_SPECTRAL",
    "DESCRIPTOR_GROUPS",
    "DESCRIPTOR_NAMES",
    "ChannelStats",
    "derivative_matrix",
    "derivatives",
    "descriptors",
    "descriptors_batch",
    "feature_operator",
    "joint_features",
    "joint_features_np",
    "ldlj",
    "resample_episode",
    "resample_uniform",
    "sparc",
]
