"""Encoder training in several local processes with torch.distributed (`train_encoder(...,
processes=N)`, `datafarm fit --processes N`): gloo on CPU, NCCL on CUDA (one GPU per process).

The processes are started by ``torch.multiprocessing.spawn`` and meet through a file
rendezvous in a temporary folder. Each runs `train_encoder`'s own loop (`_train`) with the same
seed, so every process draws the same pools and batches; each takes the rows ``rank::N`` of a
batch, and after each backward pass the gradients, and after each step BatchNorm's running
statistics, are averaged with ``all_reduce`` (`all_reduce_mean`). The processes therefore hold
the same weights throughout, which each checks at the end; rank 0 writes the result, which
the caller loads. Noise (input noise, the latent sample, dropout) is seeded per process, so a
run is reproducible for a given N but is not the one-process run. Only the paper's objective.

Teardown. Rank 0 commits the result (a temporary name, then a rename) only after the processes
have checked that their weights agree, so from then on the result is final. A worker leaves
with ``os._exit`` once the group is destroyed, without the interpreter's finalisation: CI saw a
gloo worker abort there ("terminate called without an active exception", SIGABRT) on 1 run of
the slow suite, and 15 back-to-back runs here did not reproduce it; upstream describes gloo's
threads crashing at interpreter finalisation (pytorch/pytorch PR 179291). Should a worker still
die after the commit, the result is used and the death is logged; before it, `TrainingError`
names the process and its signal or exit code.
"""

from __future__ import annotations

import logging
import os
import sys
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
import torch.multiprocessing as mp
from torch import Tensor

from datafarm.errors import ConfigError, TrainingError
from datafarm.reference.train_encoder import EncoderTrainConfig, TrainResult, _train

log = logging.getLogger(__name__)
RESULT_NAME = "result.pt"  # rank 0's committed result, in the run's temporary folder


def all_reduce_mean(tensors: list[Tensor]) -> None:
    """Average tensors in place over the processes of the default torch.distributed group."""
    world = dist.get_world_size()
    for t in tensors:
        dist.all_reduce(t, op=dist.ReduceOp.SUM)
        t.div_(world)


def train_distributed(
    episodes: list[np.ndarray],
    cfg: EncoderTrainConfig,
    held_out_fraction: float,
    dev: torch.device,
    processes: int,
    fisher: bool,
) -> TrainResult:
    """`_train` in ``processes`` local processes (torch.multiprocessing.spawn); rank 0's result."""
    if fisher:
        raise ConfigError("training with negatives runs in one process; leave processes at 1")
    if cfg.batch_size % processes:
        raise ConfigError(f"batch_size {cfg.batch_size} must divide by processes {processes}")
    if dev.type == "cuda" and processes > torch.cuda.device_count():
        raise ConfigError(f"processes {processes} > {torch.cuda.device_count()} visible CUDA devices")
    with tempfile.TemporaryDirectory(prefix="datafarm-ddp-") as tmp:
        folder = Path(tmp)
        args = (processes, str(folder), episodes, cfg, held_out_fraction, dev.type)
        result_path = spawn_and_collect(_distributed_worker, args, processes, folder)
        result: TrainResult = torch.load(result_path, weights_only=False)
    return result


def spawn_and_collect(
    worker: Callable[..., None], args: tuple[Any, ...], processes: int, folder: Path
) -> Path:
    """Run ``worker(rank, *args)`` in ``processes`` spawned processes -> the committed result's
    path (``folder / RESULT_NAME``).

    A process that dies (a signal, a non-zero exit, an exception) before the result exists raises
    `TrainingError` naming it; one that dies after the commit is logged and the result is used,
    since rank 0 commits only once every process has finished and agreed (module docstring).
    """
    result_path = folder / RESULT_NAME
    try:
        mp.spawn(worker, args=args, nprocs=processes, join=True)
    except (mp.ProcessExitedException, mp.ProcessRaisedException) as exc:  # died, or raised
        if not result_path.exists():
            raise TrainingError(f"encoder training failed: {_describe(exc)}") from exc
        log.warning("a training process died after the result was committed (%s); using the result",
                    _describe(exc))  # fmt: skip
    if not result_path.exists():
        raise TrainingError("encoder training ended without a result (rank 0 wrote none)")
    return result_path


def _describe(exc: BaseException) -> str:
    """One line for a worker's death: spawn's own message for a signal or an exit code, or the
    process and the last line of its traceback (the exception itself) for an exception."""
    lines = [line.strip() for line in str(exc).splitlines() if line.strip()]
    if isinstance(exc, mp.ProcessRaisedException) and lines:
        return f"process {exc.error_index} raised {lines[-1]}"
    return lines[0] if lines else type(exc).__name__


def commit_result(obj: object, folder: str) -> None:
    """Save rank 0's result under a temporary name and rename it to ``RESULT_NAME`` (atomic)."""
    tmp = Path(folder) / f"{RESULT_NAME}.tmp"
    torch.save(obj, tmp)
    os.replace(tmp, Path(folder) / RESULT_NAME)


def leave_process() -> None:
    """End a spawned worker now, without interpreter finalisation (module docstring, Teardown)."""
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(0)


def _distributed_worker(
    rank: int,
    world: int,
    folder: str,
    episodes: list[np.ndarray],
    cfg: EncoderTrainConfig,
    held_out_fraction: float,
    device_type: str,
) -> None:
    """One process of `train_distributed`: join the group (a file rendezvous), train, rank 0 saves."""
    backend = "nccl" if device_type == "cuda" else "gloo"
    dev = torch.device("cuda", rank) if device_type == "cuda" else torch.device("cpu")
    torch.set_num_threads(max(1, torch.get_num_threads() // world))
    dist.init_process_group(backend, init_method=f"file://{folder}/rendezvous", rank=rank, world_size=world)
    try:
        torch.manual_seed(cfg.seed)
        result = _train(episodes, cfg, held_out_fraction, False, dev, world)
        flat = torch.cat([v.detach().double().flatten() for v in result.encoder_state.values()]).to(dev)
        low, high = flat.clone(), flat.clone()
        dist.all_reduce(low, op=dist.ReduceOp.MIN)
        dist.all_reduce(high, op=dist.ReduceOp.MAX)
        assert torch.equal(low, high), "the processes' encoders diverged"  # the gradients are shared
        if rank == 0:
            commit_result(result, folder)
        dist.barrier()
    finally:
        dist.destroy_process_group()
    leave_process()  # only after a clean finish: an exception above reaches spawn's error file


__all__ = ["all_reduce_mean", "commit_result", "leave_process", "spawn_and_collect", "train_distributed"]
