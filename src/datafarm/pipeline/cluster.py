"""Generation attempts on a Ray cluster (`datafarm generate --ray`).

`ray_outcomes` is the Ray counterpart of the local process pool in `datafarm.pipeline.generate`:
it yields the same `AttemptOutcome` of each seed, in seed order, so `generate` commits exactly
what a one-process run with the same seeds commits (the dataset is written only by the calling
process; workers return encoded episodes, so the cluster's nodes need no shared filesystem).

- **The cluster**: ``address = "local"`` starts a Ray cluster on this machine with `cpus` CPUs
  (stopped again when the run ends); any other address (``"auto"``, ``"HOST:6379"``,
  ``"ray://HOST:10001"``) connects to a running one, whose nodes must have datafarm installed.
  ``MUJOCO_GL`` (offscreen rendering) and the caller's BLAS/OpenMP thread settings are passed
  to the workers, which use one torch thread each, as the local worker processes do.
- **Workers**: one actor per CPU (`AttemptActor`, ``num_cpus=1``), capped by the number of seeds.
  Each builds its planner hooks once from the reference model, which the caller loads once and
  puts in Ray's object store (not one file read per worker or per attempt). A free actor takes
  the next seed, as the process pool's ``imap(chunksize=1)`` does.
- **Failures**: an attempt whose actor died (killed, out of memory, its node lost) or that
  raised is retried once, first in the queue, on a fresh actor where the old one died; if it
  fails again it is recorded as the outcome ``"worker failure"`` with the reason, and the run
  goes on. An actor that cannot start at all (datafarm missing on a node, say) stops the run
  with a one-line `DataError` naming the cause.

Ray's own scheduling decides where each attempt runs; nothing about a seed's result depends on
it (each attempt builds its scene, station and planner state from the seed alone).
"""

from __future__ import annotations

import os
import signal
import threading
from collections import deque
from collections.abc import Generator, Sequence
from typing import Any

from datafarm.errors import ConfigError, DataError
from datafarm.pipeline.generate import (
    STAGES,
    AttemptOutcome,
    AttemptRecord,
    _exit_on_signal,
    _init_worker,
    _worker_attempt,
)
from datafarm.reference.bundle import ReferenceModel

LOCAL = "local"
THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")
RETRIES = 1  # extra tries of an attempt whose worker failed
WORKER_FAILURE = "worker failure"


class AttemptActor:
    """A Ray actor running generation attempts with planner hooks built once (`_init_worker`)."""

    def __init__(self, *init_args: Any) -> None:
        _init_worker(*init_args)

    def ready(self) -> int:
        return os.getpid()

    def attempt(self, seed: int) -> AttemptOutcome:
        return _worker_attempt(seed)


def _one_line(exc: BaseException) -> str:
    """The last non-empty line of an exception's text (Ray's errors carry the remote traceback)."""
    lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
    return f"{type(exc).__name__}: {lines[-1] if lines else ''}"


def connect(address: str, cpus: int) -> bool:
    """Start a local cluster of `cpus` CPUs (address "local") or connect to `address`; returns
    whether this call started Ray (and so must shut it down). A Ray already initialised in this
    process is used as it is."""
    import ray

    if ray.is_initialized():
        return False
    # The caller's thread settings, as spawned local workers inherit them: OpenBLAS splits its
    # sums by thread count, so a worker with other settings writes other bytes (measured: the
    # second tray episode differed with OMP_NUM_THREADS unset here, 2 BLAS threads, and Ray's
    # default of 1 in its workers). Where they are unset Ray's default stays: one per worker.
    env = {k: os.environ[k] for k in THREAD_VARIABLES if k in os.environ}
    env["MUJOCO_GL"] = os.environ.get("MUJOCO_GL", "egl")
    common: dict[str, Any] = {
        "include_dashboard": False, "log_to_driver": False, "configure_logging": False,
        "runtime_env": {"env_vars": env}, "namespace": "datafarm",
    }  # fmt: skip
    if address != LOCAL:
        check_reachable(address)
    try:
        if address == LOCAL:
            ray.init(num_cpus=cpus, **common)
        else:
            ray.init(address=address, **common)
    except Exception as exc:  # Ray's connection errors are of several types
        raise ConfigError(f"--ray {address}: cannot start or reach a Ray cluster: {_one_line(exc)}") from exc
    return True


def check_reachable(address: str, timeout: float = 10.0) -> None:
    """Raise ConfigError unless something accepts a TCP connection at a HOST:PORT address
    (``ray://HOST:PORT`` too; "auto" is left to Ray, which fails at once when no cluster runs
    here). Ray itself keeps retrying an address where nothing listens for minutes."""
    import socket

    if address == "auto":
        return
    host, sep, port = address.removeprefix("ray://").rpartition(":")
    if not sep or not host or not port.isdigit():
        raise ConfigError(f"--ray {address}: expected 'local', 'auto', HOST:PORT or ray://HOST:PORT")
    try:
        socket.create_connection((host, int(port)), timeout=timeout).close()
    except OSError as exc:
        raise ConfigError(f"--ray {address}: no Ray cluster answers there ({exc.strerror or exc})") from exc


def cluster_cpus() -> int:
    """CPUs of the connected cluster (at least 1)."""
    import ray

    return max(1, int(ray.cluster_resources().get("CPU", 1)))


def _failed(seed: int, reason: str) -> AttemptOutcome:
    return AttemptOutcome(AttemptRecord(seed, WORKER_FAILURE, reason, dict.fromkeys(STAGES, 0.0)))


def ray_outcomes(
    seeds: Sequence[int], address: str, workers: int, init_args: tuple[Any, ...]
) -> Generator[AttemptOutcome, None, None]:
    """Outcomes of `seeds` in seed order, run by actors on a Ray cluster (the module docstring).

    workers: actors to run (0: one per CPU of the cluster; with address "local", the local
    cluster's CPUs, 0 meaning all of this machine's). init_args: `_init_worker`'s arguments; a
    loaded `ReferenceModel` in them goes to the object store once. Closing the iterator kills
    the actors (and stops a cluster this call started).
    """
    import ray

    local_cpus = workers or os.cpu_count() or 1
    started = connect(address, local_cpus)
    # SIGTERM as SystemExit, so that the `finally` below kills the actors (as the process pool does).
    main = signal.getsignal(signal.SIGTERM) if threading.current_thread() is threading.main_thread() else None
    if main is not None:
        signal.signal(signal.SIGTERM, _exit_on_signal)
    actors: list[Any] = []
    try:
        count = min(len(seeds), workers or cluster_cpus())
        args = tuple(ray.put(a) if isinstance(a, ReferenceModel) else a for a in init_args)
        remote = ray.remote(num_cpus=1, max_restarts=0, max_task_retries=0)(AttemptActor)

        def new_actor() -> Any:
            actor = remote.remote(*args)
            actors.append(actor)
            return actor

        pool = [new_actor() for _ in range(count)]
        try:
            ray.get([a.ready.remote() for a in pool])
        except Exception as exc:
            raise DataError(f"--ray {address}: a worker could not start: {_one_line(exc)}") from exc
        yield from _schedule(seeds, pool, new_actor)
    finally:
        for actor in actors:
            ray.kill(actor, no_restart=True)
        if started:
            ray.shutdown()
        if main is not None:
            signal.signal(signal.SIGTERM, main)


def _schedule(seeds: Sequence[int], pool: list[Any], new_actor: Any) -> Generator[AttemptOutcome, None, None]:
    """Run seeds on the actors in `pool` (one attempt each at a time), yield outcomes in seed order."""
    import ray
    from ray.exceptions import RayActorError

    queue, tries = deque(seeds), dict.fromkeys(seeds, 0)
    running: dict[Any, tuple[Any, int]] = {}  # object ref -> (actor, seed)
    done: dict[int, AttemptOutcome] = {}

    def dispatch(actor: Any) -> None:
        if queue:
            seed = queue.popleft()
            running[actor.attempt.remote(seed)] = (actor, seed)

    for actor in pool:
        dispatch(actor)
    for seed in seeds:
        while seed not in done:
            (ref,), _ = ray.wait(list(running), num_returns=1)
            actor, s = running.pop(ref)
            try:
                done[s] = ray.get(ref)
            except Exception as exc:  # the actor died, or the attempt raised in it
                if isinstance(exc, RayActorError):
                    actor = new_actor()
                tries[s] += 1
                if tries[s] <= RETRIES:
                    queue.appendleft(s)
                else:
                    done[s] = _failed(s, _one_line(exc))
            dispatch(actor)
        yield done.pop(seed)
