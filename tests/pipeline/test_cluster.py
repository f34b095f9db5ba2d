"""Generation on a Ray cluster (`datafarm.pipeline.cluster`): a real local Ray cluster, real
attempts, and real worker processes killed mid-attempt."""

from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from datafarm.errors import ConfigError, InputError
from datafarm.pipeline.cluster import check_reachable
from datafarm.pipeline.generate import WALL_TIME_FILES, GenerateConfig


def digests(root: Path) -> dict[str, str]:
    """sha256 of every file under root but those that record wall times, by relative path."""
    out = {}
    for path in sorted(root.rglob("*")):
        rel = str(path.relative_to(root))
        if path.is_file() and rel not in WALL_TIME_FILES:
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


def _generate(
    out: Path, *options: str, images: bool = False, task: str = "tray", n: int = 2
) -> subprocess.CompletedProcess[str]:
    """`datafarm generate --task TASK --n N` (tray and 2 by default) in a subprocess with one
    BLAS/OpenMP thread: the dataset's bytes depend on the thread count (OpenBLAS splits its sums
    by it), and Ray starts its workers with one unless the caller sets it, so the comparisons pin
    it everywhere."""
    exe = Path(sys.executable).with_name("datafarm")
    argv = [str(exe), "generate", "--task", task, "--n", str(n), "--max-attempts", str(n + 1),
            "--out", str(out)]  # fmt: skip
    env = os.environ | {"OMP_NUM_THREADS": "1"}
    return subprocess.run(
        [*argv, *([] if images else ["--no-images"]), *options], env=env, capture_output=True, text=True,
        timeout=1800, check=True,
    )  # fmt: skip


@pytest.mark.slow
def test_a_local_ray_cluster_writes_the_same_bytes_as_one_process(tmp_path: Path) -> None:
    """Tray seeds 0 and 1, images on, through the CLI in one process and on a local 2-CPU Ray
    cluster: every file but the two that record wall times is identical, and the log has both
    attempts in seed order."""
    _generate(tmp_path / "one", images=True)
    _generate(tmp_path / "ray", "--ray", "local", "--workers", "2", images=True)
    a, b = digests(tmp_path / "one"), digests(tmp_path / "ray")
    assert sum(k.endswith(".parquet") for k in a) == 2
    assert a == b, sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))
    log = [json.loads(x) for x in (tmp_path / "ray" / "meta" / "generate_log.jsonl").read_text().splitlines()]
    assert [row["seed"] for row in log] == [0, 1] and all(r["seconds"]["plan"] > 0 for r in log)


@pytest.mark.slow
def test_four_plate_demonstrations_on_ray_match_one_process(tmp_path: Path) -> None:
    """Issue 22's check as it is worded: 4 plate demonstrations (images off, to keep CI's time)
    on a local 2-CPU Ray cluster hold the same bytes as one process's."""
    _generate(tmp_path / "one", task="plate", n=4)
    _generate(tmp_path / "ray", "--ray", "local", "--workers", "2", task="plate", n=4)
    a, b = digests(tmp_path / "one"), digests(tmp_path / "ray")
    info = json.loads((tmp_path / "ray" / "meta" / "info.json").read_text())
    assert info["total_episodes"] == 4 and sum(k.endswith(".parquet") for k in a) == 4
    assert a == b, sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))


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
    dataset holds the same bytes as a run where nothing was killed."""
    killed: list[int] = []

    def kill_one() -> None:
        deadline = time.monotonic() + 300.0
        while time.monotonic() < deadline and not killed:
            pids = _actor_pids()
            if len(pids) >= 2:
                time.sleep(3.0)  # the workers are past their start-up and planning
                os.kill(pids[0], signal.SIGKILL)
                killed.append(pids[0])
            time.sleep(0.2)

    thread = threading.Thread(target=kill_one, daemon=True)
    thread.start()
    _generate(tmp_path / "ray", "--ray", "local", "--workers", "2")
    thread.join()
    assert killed, "no worker was killed"
    log = [json.loads(x) for x in (tmp_path / "ray" / "meta" / "generate_log.jsonl").read_text().splitlines()]
    assert [(row["seed"], row["outcome"]) for row in log] == [(0, "success"), (1, "success")]
    _generate(tmp_path / "one")
    assert digests(tmp_path / "ray") == digests(tmp_path / "one")
