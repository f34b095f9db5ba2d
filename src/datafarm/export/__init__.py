"""Dataset writers: LeRobot v2.1 (openpi's DROID fine-tuning layout) and LeRobot v3.0."""

from datafarm.export.lerobot import (
    IMAGE_KEYS,
    IMAGE_SHAPE,
    DatasetSpec,
    LeRobotWriter,
)

__all__ = ["IMAGE_KEYS", "IMAGE_SHAPE", "DatasetSpec", "LeRobotWriter"]
