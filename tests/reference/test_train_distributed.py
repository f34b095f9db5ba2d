"""Encoder training in 2 processes with torch.distributed (gloo on CPU): gradients averaged, the
processes kept identical, the result reproducible, the data side the same as one process'."""

from __future__ import annotations

import logging
import os
import time
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.multiprocessing as mp

from datafarm.errors import ConfigError, InputError, TrainingError
from datafarm.reference.distributed import RESULT_NAME, all_reduce_mean, commit_result, spawn_and_collect
from datafarm.reference.train_encoder import EncoderTrainConfig, train_encoder
from tests.reference.fixtures import smooth_joints

TINY = EncoderTrainConfig(
    epochs=2, steps_per_epoch=3, batch_size=8, lr=3e-3, beta_warmup_epochs=1, crops_per_episode=1,
    max_window=48, eval_batch_size=64, seed=5,
)  # fmt: skip


def _episodes() -> list[np.ndarray]:
    rng = np.random.default_rng(0)
    return [smooth_joints(rng, 40 + 2 * i) for i in range(10)]


def _mean_worker(rank: int, world: int, folder: str) -> None:
    import torch.distributed as dist

    dist.init_process_group("gloo", init_method=f"file://{folder}/rv", rank=rank, world_size=world)
    t = torch.full((3,), float(rank + 1))
    all_reduce_mean([t])
    torch.save(t, f"{folder}/out{rank}.pt")
    dist.destroy_process_group()


@pytest.mark.slow  # spawning 2 processes that import torch: ~45 s on the shared 2 cores
def test_all_reduce_mean_averages_over_two_gloo_processes(tmp_path: object) -> None:
    mp.spawn(_mean_worker, args=(2, str(tmp_path)), nprocs=2, join=True)
    for rank in range(2):
        torch.testing.assert_close(torch.load(f"{tmp_path}/out{rank}.pt"), torch.full((3,), 1.5))


@pytest.mark.slow  # ~2 min on the shared 2 cores
def test_two_processes_train_reproducibly_on_the_same_data_side() -> None:
    eps = _episodes()
    a = train_encoder(eps, TINY, progress=False, processes=2)  # the workers assert they agree
    b = train_encoder(eps, TINY, progress=False, processes=2)
    for key in a.encoder_state:
        torch.testing.assert_close(a.encoder_state[key], b.encoder_state[key], rtol=0, atol=0)
    assert len(a.history) == TINY.epochs and all(np.isfinite(r.train_loss) for r in a.history)
    one = train_encoder(eps, TINY, progress=False)
    assert a.train_episodes == one.train_episodes and a.heldout_episodes == one.heldout_episodes
    np.testing.assert_array_equal(a.channel_stats.mean, one.channel_stats.mean)
    np.testing.assert_array_equal(a.descriptor_norm.center, one.descriptor_norm.center)


def test_processes_need_a_divisible_batch_and_no_negatives() -> None:
    with pytest.raises(ConfigError, match="batch_size 8 must divide by processes 3"):
        train_encoder(_episodes(), TINY, progress=False, processes=3)
    with pytest.raises(ConfigError, match="negatives runs in one process"):
        train_encoder(_episodes(), TINY, progress=False, processes=2, negatives=_episodes())
    with pytest.raises(ConfigError, match="processes must be >= 1"):
        train_encoder(_episodes(), TINY, progress=False, processes=0)


def _commit_then_abort(rank: int, folder: str) -> None:
    """Rank 0 commits a result; rank 1 then aborts, as the gloo worker did in CI's teardown."""
    if rank == 0:
        commit_result({"weights": torch.arange(3.0)}, folder)
        return
    while not (Path(folder) / RESULT_NAME).exists():
        time.sleep(0.01)
    os.abort()


def _abort_before_commit(rank: int, folder: str) -> None:
    """Rank 1 aborts at once; rank 0 would commit only after 60 s (spawn terminates it first)."""
    if rank == 1:
        os.abort()
    time.sleep(60)
    commit_result({"weights": torch.arange(3.0)}, folder)


def _raise_in_rank_1(rank: int, folder: str) -> None:
    """Rank 1 raises a datafarm error, as a bad episode inside a worker would."""
    if rank == 1:
        raise InputError("episode 3: 2 frames, need >= 30")
    time.sleep(60)


@pytest.mark.slow  # three spawns of 2 processes that import torch: ~40 s on the shared 2 cores
def test_a_worker_death_fails_the_run_only_before_the_result_is_committed(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    after = tmp_path / "after"
    after.mkdir()
    with caplog.at_level(logging.WARNING, logger="datafarm.reference.distributed"):
        path = spawn_and_collect(_commit_then_abort, (str(after),), 2, after)
    torch.testing.assert_close(torch.load(path)["weights"], torch.arange(3.0))
    assert "died after the result was committed (process 1 terminated with signal SIGABRT)" in caplog.text
    assert not (after / f"{RESULT_NAME}.tmp").exists()

    before = tmp_path / "before"
    before.mkdir()
    with pytest.raises(
        TrainingError, match=r"^encoder training failed: process 1 terminated with signal SIGABRT$"
    ):
        spawn_and_collect(_abort_before_commit, (str(before),), 2, before)
    assert not list(before.iterdir())

    raised = tmp_path / "raised"
    raised.mkdir()
    with pytest.raises(
        TrainingError, match=r"process 1 raised .*InputError: episode 3: 2 frames, need >= 30$"
    ):
        spawn_and_collect(_raise_in_rank_1, (str(raised),), 2, raised)
