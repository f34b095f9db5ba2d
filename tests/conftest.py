"""Shared fixtures. Everything is built in the test (tmp_path); nothing is downloaded."""

from __future__ import annotations

import datafarm  # noqa: F401  (first: it selects MuJoCo's offscreen GL backend before mujoco loads)

# isort: split
from pathlib import Path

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


@pytest.fixture(scope="session")
def demo_bundle(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """(corpus, bundle): `datafarm reference synth --episodes 300` then `datafarm fit --schedule demo`,
    through the CLI, once per session (a few minutes; only slow tests use it)."""
    from typer.testing import CliRunner

    from datafarm.cli import app

    root = tmp_path_factory.mktemp("demo_bundle")
    corpus, out = root / "corpus", root / "model"
    runner = CliRunner()
    result = runner.invoke(
        app, ["reference", "synth", "--episodes", "300", "--seed", "0", "--out", str(corpus)]
    )
    assert result.exit_code == 0, result.output
    result = runner.invoke(app, ["fit", "--reference", str(corpus), "--out", str(out), "--schedule", "demo"])
    assert result.exit_code == 0, result.output
    return corpus, out
