"""Benchmark: a real `datafarm generate` killed with SIGKILL at 20 random moments, with
`--workers 2` and with `--ray local`, then resumed to the end (issue 22's crash-safety check).

Each engine's run is `datafarm generate --task tray --mode raw --format lerobot` with images
(one mp4 per episode and camera, so a cut video would show). It is started, killed after a
seeded random delay, checked, and started again, 20 times; a last start runs to N. After each
kill:
- every committed episode reads back (`read_episodes`, validated), the episode count and the
  frame count agree with `meta/info.json`, and each episode's three mp4s hold as many frames
  (demuxed packets) as its parquet rows: a corrupt dataset is counted;
- every episode committed before holds the same frames (a digest of its arrays), and the
  alignment log lists each seed once, in seed order: lost, changed or duplicated episodes are
  counted;
- the killed process's descendants still alive 5 s later are counted (workers still importing
  when their parent died end once they reach the pool's initializer, `datafarm.procs`; Ray's
  dashboard and runtime-env agents once they notice their raylet is gone, so they are counted
  apart), and after the last run every one of them must be gone.
The kills fall at delays drawn uniformly up to 1.5 times the uninterrupted run's time to its
first commit, measured in the same run, so that some runs commit before they die whatever the
load (a cap of 90 s on a loaded machine, where the first commit took longer, let none commit).
The finished datasets are compared byte for byte with an uninterrupted `--workers 2` run of the
same seeds (the baseline, run first; `meta/generate_log.jsonl` and `meta/alignment.jsonl`
record wall times and are left out), and the wall time of the killed-and-resumed run is given
as a ratio to it.

    .venv/bin/python -m bench --only bench_kill [--quick]
"""

from __future__ import annotations

import hashlib
import json
import os
import random
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import av
import pyarrow.parquet as pq

from datafarm.pipeline.generate import WALL_TIME_FILES

TASK = "tray"
ENGINES = {"workers": ["--workers", "2"], "ray": ["--ray", "local", "--workers", "2"]}
RAY_AGENTS = ("DashboardAgent", "RuntimeEnvAgent")


def command(root: Path, n: int, engine: str) -> list[str]:
    exe = Path(sys.executable).with_name("datafarm")
    return [
        str(exe), "generate", "--task", TASK, "--mode", "raw", "--n", str(n), "--format", "lerobot",
        "--out", str(root), *ENGINES[engine],
    ]  # fmt: skip


def descendants(pid: int) -> list[int]:
    """Every process below `pid`, from /proc (children first found, breadth first)."""
    children: dict[int, list[int]] = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        children.setdefault(int(fields[1]), []).append(int(stat.parent.name))
    found, todo = [], [pid]
    while todo:
        kids = children.get(todo.pop(0), [])
        found += kids
        todo += kids
    return found


def alive(pid: int) -> str | None:
    """The command line of a live (not zombie) process, else None."""
    try:
        if Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] == "Z":
            return None
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
    except OSError:
        return None


def video_frames(path: Path) -> int:
    """Frames in an mp4, by demuxing its video packets (no decoding)."""
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        return sum(1 for packet in container.demux(stream) if packet.size)


def check(root: Path, seen: dict[int, str], videos_ok: set[tuple[str, int]]) -> dict[str, int]:
    """Read the dataset at `root` back; count corrupt, lost/changed and duplicated episodes
    against `seen` (episode index -> digest, updated) and return the counts."""
    from datafarm.reference.readers import read_episodes

    counts = {"episodes": 0, "corrupt": 0, "lost_or_changed": 0, "duplicated": 0}
    info_path = root / "meta" / "info.json"
    if not info_path.is_file():
        counts["lost_or_changed"] = len(seen)
        return counts
    try:
        info = json.loads(info_path.read_text())
        if info["total_episodes"] == 0:  # killed before its first commit: nothing may be listed
            assert not list(root.glob("meta/episodes/*/*.parquet")), "episode metadata without episodes"
            counts["lost_or_changed"] = len(seen)
            return counts
        episodes = list(read_episodes(root, source_prefix="datafarm"))
        assert len(episodes) == info["total_episodes"], "episode count"
        assert sum(e.num_frames for e in episodes) == info["total_frames"], "frame count"
        meta = [
            row
            for f in sorted(root.glob("meta/episodes/chunk-*/file-*.parquet"))
            for row in pq.read_table(f).to_pylist()
        ]
        assert [m["episode_index"] for m in meta] == list(range(len(episodes))), "episode metadata"
        for m in meta:
            for key in (k for k, ft in info["features"].items() if ft["dtype"] == "video"):
                rel = info["video_path"].format(
                    video_key=key,
                    chunk_index=m[f"videos/{key}/chunk_index"],
                    file_index=m[f"videos/{key}/file_index"],
                )
                stat = (root / rel).stat()
                if (rel, stat.st_size) not in videos_ok:
                    assert video_frames(root / rel) == m["length"], f"{rel}: frames"
                    videos_ok.add((rel, stat.st_size))
    except Exception as exc:  # any failure to read back is a corrupt dataset
        print(f"      corrupt: {type(exc).__name__}: {exc}")
        counts["corrupt"] = 1
        return counts
    counts["episodes"] = len(episodes)
    for i, ep in enumerate(episodes):
        digest = hashlib.sha256(
            ep.joint_position.tobytes()
            + (b"" if ep.actions is None else ep.actions.tobytes())
            + ep.source.encode()
        ).hexdigest()
        if seen.get(i, digest) != digest:
            counts["lost_or_changed"] += 1
        seen[i] = digest
    counts["lost_or_changed"] += sum(1 for i in seen if i >= len(episodes))
    lines = (root / "meta" / "alignment.jsonl").read_text().splitlines()
    seeds = [json.loads(line)["seed"] for line in lines if line.strip()]
    counts["duplicated"] = len(seeds) - len(set(seeds)) + (seeds != sorted(seeds))
    return counts


def files(root: Path) -> dict[str, bytes]:
    return {
        str(p.relative_to(root)): p.read_bytes()
        for p in sorted(root.rglob("*"))
        if p.is_file() and str(p.relative_to(root)) not in WALL_TIME_FILES
    }


def committed(root: Path) -> int:
    try:
        return int(json.loads((root / "meta" / "info.json").read_text())["total_episodes"])
    except (OSError, ValueError, KeyError):
        return 0


def uninterrupted(root: Path, n: int) -> tuple[float, float]:
    """Run to N without a kill -> (wall seconds, seconds from the start to the first commit)."""
    t0 = time.perf_counter()
    proc = subprocess.Popen(command(root, n, "workers"), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    first = None
    while proc.poll() is None:
        if first is None and committed(root) > 0:
            first = time.perf_counter() - t0
        time.sleep(0.2)
    assert proc.returncode == 0, proc.stderr.read() if proc.stderr else proc.returncode
    wall = time.perf_counter() - t0
    return wall, wall if first is None else first


def killed_run(
    root: Path, n: int, engine: str, kills: int, max_delay_s: float, rng: random.Random
) -> dict[str, float]:
    names = ("kills", "finished_before_kill", "runs_that_committed", "corrupt", "lost_or_changed",
             "duplicated", "alive_5s", "ray_agents_5s", "survivors_at_end")  # fmt: skip
    totals = dict.fromkeys(names, 0.0)
    seen: dict[int, str] = {}
    videos_ok: set[tuple[str, int]] = set()
    every: list[int] = []  # every killed run's processes
    t0 = time.perf_counter()
    for k in range(kills):
        delay = rng.uniform(1.0, max_delay_s)
        proc = subprocess.Popen(command(root, n, engine), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        try:
            proc.wait(timeout=delay)
            totals["finished_before_kill"] += 1
            below: list[int] = []
        except subprocess.TimeoutExpired:
            below = descendants(proc.pid)
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait()
            totals["kills"] += 1
        every += below
        time.sleep(5.0)
        left = [cmd for cmd in map(alive, below) if cmd]
        agents = sum(any(a in cmd for a in RAY_AGENTS) for cmd in left)
        totals["ray_agents_5s"] += agents
        totals["alive_5s"] += len(left) - agents
        before = len(seen)
        counts = check(root, seen, videos_ok)
        totals["runs_that_committed"] += counts["episodes"] > before
        for key in ("corrupt", "lost_or_changed", "duplicated"):
            totals[key] += counts[key]
        print(f"    {engine} kill {k + 1:2d} at {delay:5.1f} s: {counts['episodes']} committed, "
              f"{len(left) - agents} processes and {agents} Ray agents alive 5 s later",
              flush=True)  # fmt: skip
    final = subprocess.run(command(root, n, engine), capture_output=True, text=True)
    totals["final_rc"] = float(final.returncode)
    totals["final_episodes"] = float(check(root, seen, videos_ok)["episodes"])
    totals["wall_s"] = time.perf_counter() - t0
    # Processes still starting (importing) when their parent died end once they reach the pool
    # initializer; Ray's agents once they notice their raylet is gone: none may be left by now.
    totals["survivors_at_end"] = float(sum(alive(p) is not None for p in every))
    return totals


def run(quick: bool = False) -> dict[str, float]:
    n, kills = (2, 3) if quick else (8, 20)  # N: more than 20 killed runs commit, so each is killed
    rng = random.Random(22)
    figures: dict[str, float] = {"demonstrations": float(n), "kills_per_engine": float(kills)}
    with tempfile.TemporaryDirectory() as tmp:
        base = Path(tmp) / "uninterrupted"
        figures["uninterrupted_wall_s"], figures["first_commit_s"] = uninterrupted(base, n)
        # Delays up to 1.5 times the first commit's time (a success is committed once the
        # attempt after it is done): some runs commit before the kill, and others die while
        # starting, planning, rendering or writing.
        max_delay_s = 1.5 * figures["first_commit_s"]
        figures["max_delay_s"] = max_delay_s
        reference = files(base)
        for engine in ENGINES:
            root = Path(tmp) / engine
            totals = killed_run(root, n, engine, kills, max_delay_s, rng)
            got = files(root)
            differing = sorted(got.keys() ^ reference.keys()) + [
                k for k in sorted(got.keys() & reference.keys()) if got[k] != reference[k]
            ]
            print(f"    {engine}: files differing from the uninterrupted run: {differing or 'none'}")
            totals["files_differing_from_uninterrupted"] = float(len(differing))
            totals["wall_over_uninterrupted"] = totals["wall_s"] / figures["uninterrupted_wall_s"]
            figures |= {f"{engine}_{k}": v for k, v in totals.items()}
    for k, v in figures.items():
        print(f"{k:>44}: {v:.4f}")
    return figures


if __name__ == "__main__":
    run(quick="--quick" in sys.argv[1:])
