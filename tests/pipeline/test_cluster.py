"""Generation on a Ray cluster (`datafarm.pipeline.cluster`): a real local Ray cluster, real
attempts, and real worker processes killed mid-attempt."""

from __future__ import annotations

import hashlib
import json
import os
import signal
import threading
import time
from pathlib import Path

import pytest
import torch

from datafarm.errors import ConfigError, InputError
from datafarm.pipeline.cluster import WORKER_FAILURE, check_reachable
from datafarm.pipeline.generate import GenerateConfig, generate

# The files that record wall times (per-attempt seconds, the aligners' clocks): everything else
# of a dataset is the same byte for byte however the run was spread.
TIMED = {"meta/generate_log.jsonl", "meta/alignment.jsonl"}


def digests(root: Path) -> dict[str, str]:
    """sha256 of every file under root but the timed ones, by relative path."""
    out = {}
    for path in sorted(root.rglob("*")):
        rel = str(path.relative_to(root))
        if path.is_file() and rel not in TIMED:
            out[rel] = hashlib.sha256(path.read_bytes()).hexdigest()
    return out


def test_addresses_are_checked_before_any_work() -> None:
    for bad in ("head-node", "ray://", "host:port", ":6379"):
        with pytest.raises(ConfigError, match="expected 'local', 'auto', HOST:PORT"):
            check_reachable(bad)
    with pytest.raises(ConfigError, match="no Ray cluster answers there"):
        check_reachable("127.0.0.1:1")  # nothing listens on port 1
    with pytest.raises(InputError, match="--workers must be >= 1"):
        GenerateConfig("plate", workers=0)  # 0 (one per CPU) only means something with --ray
    assert GenerateConfig("plate", workers=0, ray="local").workers == 0
    with pytest.raises(InputError, match="--ray needs an address"):
        GenerateConfig("plate", ray=" ")


@pytest.mark.slow
def test_a_local_ray_cluster_writes_the_same_bytes_as_one_process(tmp_path: Path) -> None:
    """Tray seeds 0 and 1, images on, in this process and on a local 2-CPU Ray cluster: every
    file but the two that record wall times is identical, and the log has both attempts."""
    torch.set_num_threads(1)  # the workers' setting
    one = generate("tray", n=2, seed=0, out=tmp_path / "one", max_attempts=3)
    ray = generate("tray", n=2, seed=0, out=tmp_path / "ray", max_attempts=3, workers=2, ray="local")
    assert one.successes == ray.successes == 2
    a, b = digests(tmp_path / "one"), digests(tmp_path / "ray")
    assert any(k.endswith(".parquet") for k in a)
    assert a == b, sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))
    log = [json.loads(x) for x in (tmp_path / "ray" / "meta" / "generate_log.jsonl").read_text().splitlines()]
    assert [row["seed"] for row in log] == [0, 1] and all(r["seconds"]["plan"] > 0 for r in log)


def _parent(pid: int) -> int:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return 0
    return int(stat.rsplit(")", 1)[1].split()[1])


def _actor_pids() -> list[int]:
    """This process's descendants whose title Ray set to one of our attempt actors' (the local
    cluster's raylet is our child, its workers its children): never another run's workers."""
    me, pids = os.getpid(), []
    for proc in Path("/proc").iterdir():
        if not proc.name.isdigit():
            continue
        try:
            cmd = (proc / "cmdline").read_bytes()
        except OSError:
            continue
        if b"AttemptActor" not in cmd:
            continue
        pid = ancestor = int(proc.name)
        while ancestor > 1 and ancestor != me:
            ancestor = _parent(ancestor)
        if ancestor == me:
            pids.append(pid)
    return pids


@pytest.mark.slow
def test_an_attempt_whose_worker_is_killed_is_retried(tmp_path: Path) -> None:
    """SIGKILL one Ray worker while it plans: its seed is retried once on a fresh worker, and the
    dataset holds the same episodes as a run where nothing was killed."""
    torch.set_num_threads(1)
    killed: list[int] = []

    def kill_one() -> None:
        deadline = time.monotonic() + 120.0
        while time.monotonic() < deadline and not killed:
            pids = _actor_pids()
            if len(pids) >= 2:
                time.sleep(3.0)  # the workers are past their start-up and planning
                os.kill(pids[0], signal.SIGKILL)
                killed.append(pids[0])
            time.sleep(0.2)

    thread = threading.Thread(target=kill_one, daemon=True)
    thread.start()
    out = generate(
        "tray", n=2, seed=0, out=tmp_path / "ray", images=False, max_attempts=3, workers=2, ray="local"
    )
    thread.join()
    assert killed, "no worker was killed"
    assert out.successes == 2 and WORKER_FAILURE not in out.failures
    ref = generate("tray", n=2, seed=0, out=tmp_path / "one", images=False, max_attempts=3)
    assert digests(tmp_path / "ray") == digests(tmp_path / "one")
    assert [r.seed for r in out.attempts] == [r.seed for r in ref.attempts]
