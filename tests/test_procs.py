"""`die_with_parent`: a pool worker ends when its parent is killed with SIGKILL (a real parent
process, a real pool), and a worker without it outlives the parent (what the module fixes)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time

import pytest

PARENT = textwrap.dedent(
    """
    import multiprocessing, os, sys, time
    from datafarm.procs import die_with_parent

    def report(_):
        return os.getpid()

    def nothing():
        pass

    if __name__ == "__main__":
        init = die_with_parent if sys.argv[1] == "armed" else nothing
        pool = multiprocessing.get_context("spawn").Pool(2, init)
        print(*sorted(set(pool.map(report, range(8), chunksize=1))), flush=True)
        pool.apply_async(time.sleep, (60,))  # a worker busy when the parent dies
        time.sleep(60)
    """
)


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split()[2] != "Z"
    except FileNotFoundError:
        return False


def _workers_after_parent_kill(tmp_path, mode: str) -> list[int]:
    script = tmp_path / "parent.py"
    script.write_text(PARENT)
    proc = subprocess.Popen([sys.executable, str(script), mode], stdout=subprocess.PIPE, text=True)
    assert proc.stdout is not None
    workers = [int(p) for p in proc.stdout.readline().split()]
    assert workers and proc.pid not in workers
    time.sleep(0.5)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(timeout=10)
    deadline = time.monotonic() + 5.0
    while time.monotonic() < deadline and any(_alive(p) for p in workers):
        time.sleep(0.05)
    return [p for p in workers if _alive(p)]


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_workers_end_with_a_killed_parent(tmp_path) -> None:
    assert _workers_after_parent_kill(tmp_path, "armed") == []


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_without_it_a_busy_worker_outlives_a_killed_parent(tmp_path) -> None:
    left = _workers_after_parent_kill(tmp_path, "plain")
    try:
        assert left, "the control case: a plain pool's busy worker survives its parent's SIGKILL"
    finally:
        for pid in left:
            os.kill(pid, signal.SIGKILL)


def test_a_no_op_outside_a_multiprocessing_child() -> None:
    from datafarm.procs import die_with_parent

    die_with_parent()  # the test process itself: nothing to arm, and it must not exit
