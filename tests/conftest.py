"""Shared fixtures. Everything is built in the test (tmp_path); nothing is downloaded."""

from __future__ import annotations

import datafarm  # noqa: F401  (first: it selects MuJoCo's offscreen GL backend before mujoco loads)

# isort: split
import mujoco
import numpy as np
import pytest
import torch

from datafarm.robot import mj_model

# One intra-op torch thread for the whole session (fixtures of every scope included):
# reproducible float results, and no oversubscription of a 2-core machine.
torch.set_num_threads(1)


@pytest.fixture(scope="session")
def robot_model() -> mujoco.MjModel:
    """Robot + table model, compiled once per session (do not mutate)."""
    return mj_model()


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(0)
