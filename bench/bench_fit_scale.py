"""Benchmark: peak memory and wall time of `datafarm fit` against corpus size, extrapolated to DROID.

`datafarm fit` streams the corpus once and keeps bounded samples (`datafarm.reference.stream`),
so its peak memory should stay flat with corpus size and its wall time grow with the read only.
Each size is one `datafarm fit --schedule demo` subprocess on the first N episodes of one
synthetic corpus in our layout (`datafarm reference synth --format v30`, no images; N chosen by
the episodes' lengths in meta/episodes so that the frames reach the size), measured with
`/usr/bin/time -v` (maximum resident set size, elapsed wall time). Ratios are against the
smallest size, measured in the same run. The extrapolation to DROID's 27 million frames
(labelled est) fits wall = a + b * frames through the two largest sizes and takes the memory
of the largest (the samples are capped; what still grows is O(episodes) bookkeeping).

    .venv/bin/python bench/bench_fit_scale.py --corpus DIR --sizes 1000000,5000000
    .venv/bin/python bench/bench_fit_scale.py --corpus DIR --sizes 1000000,5000000 --phase read
    .venv/bin/python -m bench --only bench_fit_scale --quick      # 40k / 160k frames, built here

Measured 2026-12-24 (2 cores shared with other jobs: wall times inflated and noisy), corpus
`datafarm reference synth -n 18900 --seed 7 --format v30` (4,905,822 frames), ``--phase read``:
1,000,516 frames 0.587 GB / 27.0 s; 4,905,822 frames 0.846 GB (1.44x) / 99.7 s (3.69x);
18.6 s per further million frames; est DROID 8.5 min. The whole fit (``--phase fit``, demo
schedule, run by hand with the same command): 1,000,516 frames 2.64 GB, 39 min 17 s (E_phi
2,105 s, the cores shared with four other jobs); 4,905,822 frames 3.73 GB (1.41x), 5 min 17 s
(E_phi 236 s, cores nearly idle): the wall times are not comparable. Rerun by hand with
`OMP_NUM_THREADS=1` beside three other jobs: the first 1,002,508 frames 2.61 GB, 7.9 min; an
exact 5M corpus (`-n 19400`, 5,040,707 frames) 1.75 GB, 7.9 min. Peak RSS varies by up to
1 GB between runs of the same size (how much freed memory the allocator keeps), more than it
grows with the corpus.
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

DROID_FRAMES = 27_000_000
VENV_BIN = Path(sys.executable).parent


def episodes_for(corpus: Path, frames: int) -> tuple[int, int]:
    """(episodes, their frames): the fewest first episodes of a v3.0 corpus holding >= frames."""
    files = sorted(corpus.glob("meta/episodes/chunk-*/file-*.parquet"))
    lengths = np.concatenate(
        [pq.read_table(f, columns=["length"]).column("length").to_numpy() for f in files]
    )
    total = np.cumsum(lengths)
    n = int(np.searchsorted(total, frames) + 1)
    if n > len(lengths):
        raise SystemExit(f"{corpus}: holds {int(total[-1]):,} frames, fewer than {frames:,}")
    return n, int(total[n - 1])


# The read phase alone: `datafarm fit`'s streaming pass (read, validate, hash, resample, sample)
# with the default caps, holding the samples the fit goes on with.
READ_PHASE = """
import hashlib, sys
from datafarm.reference.readers import read_episodes
from datafarm.reference.stream import hash_episode, stream_reference
stream = read_episodes(sys.argv[1], max_episodes=int(sys.argv[2]), skip_invalid=True, successful_only=True)
h = hashlib.sha256()
r = stream_reference(stream, 0.1, 0, on_episode=lambda ep: hash_episode(h, ep))
print(len(r.train_q), len(r.held_q), len(r.gmm_frames), r.moving_frames, h.hexdigest()[:12])
"""


def measure(corpus: Path, episodes: int, out: Path, phase: str = "fit") -> dict[str, float]:
    """Peak RSS (GB) and wall time (s) of one `datafarm fit` (phase "fit") or of its streaming
    read alone (phase "read") on the first `episodes` episodes."""
    if phase == "read":
        cmd = ["/usr/bin/time", "-v", sys.executable, "-c", READ_PHASE, str(corpus), str(episodes)]
    else:
        cmd = ["/usr/bin/time", "-v", str(VENV_BIN / "datafarm"), "fit", "--reference", str(corpus),
               "--out", str(out), "--max-episodes", str(episodes), "--overwrite", "--seed", "0"]  # fmt: skip
    env = {**os.environ, "COLUMNS": "120"}
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, check=False)
    if proc.returncode != 0:
        raise SystemExit(f"datafarm fit failed ({proc.returncode}): {proc.stderr[-2000:]}")
    rss_kb = int(re.search(r"Maximum resident set size \(kbytes\): (\d+)", proc.stderr).group(1))  # type: ignore[union-attr]
    clock = re.search(r"Elapsed \(wall clock\) time.*: (?:(\d+):)?(\d+):([\d.]+)", proc.stderr)
    assert clock is not None
    h, m, s = (float(g) if g else 0.0 for g in clock.groups())
    return {"peak_rss_gb": rss_kb / 1e6, "wall_s": 3600 * h + 60 * m + s}


def run(
    quick: bool = False, corpus: Path | None = None, sizes: tuple[int, ...] | None = None, phase: str = "fit"
) -> dict[str, float]:
    """Measure each size, print the table, the ratios and the DROID estimate; return the figures."""
    sizes = sizes or ((40_000, 160_000) if quick else (1_000_000, 5_000_000))
    with tempfile.TemporaryDirectory() as tmp:
        if corpus is None:
            corpus = Path(tmp) / "corpus"
            n_build = int(max(sizes) / 240) + 64  # ~265 frames per synthetic episode
            synth = [str(VENV_BIN / "datafarm"), "reference", "synth", "-n", str(n_build), "--seed", "7",
                     "--format", "v30", "--out", str(corpus)]  # fmt: skip
            subprocess.run(synth, check=True, capture_output=True)
        rows = []
        for size in sizes:
            n, frames = episodes_for(corpus, size)
            rows.append((frames, n, measure(corpus, n, Path(tmp) / f"model-{size}", phase)))
            print(f"measured {frames:,} frames ({phase}): {rows[-1][2]}", flush=True)
    base = rows[0][2]
    out: dict[str, float] = {}
    print(f"{'frames':>11} {'episodes':>9} {'peak RSS GB':>12} {'x base':>7} {'wall s':>8} {'x base':>7}")
    for frames, n, m in rows:
        rss, wall = m["peak_rss_gb"], m["wall_s"]
        print(f"{frames:>11,} {n:>9,} {rss:>12.3f} {rss / base['peak_rss_gb']:>7.2f} "
              f"{wall:>8.1f} {wall / base['wall_s']:>7.2f}")  # fmt: skip
        out[f"peak_rss_gb_{frames}"] = m["peak_rss_gb"]
        out[f"wall_s_{frames}"] = m["wall_s"]
    (f0, _, m0), (f1, _, m1) = rows[-2], rows[-1]
    slope = (m1["wall_s"] - m0["wall_s"]) / (f1 - f0)
    out["peak_rss_ratio_largest_vs_smallest"] = m1["peak_rss_gb"] / base["peak_rss_gb"]
    out["wall_ratio_largest_vs_smallest"] = m1["wall_s"] / base["wall_s"]
    out["wall_s_per_million_frames_marginal"] = slope * 1e6
    out["est_droid_wall_s"] = m1["wall_s"] + slope * (DROID_FRAMES - f1)
    out["est_droid_peak_rss_gb"] = m1["peak_rss_gb"]
    print(f"marginal wall time: {slope * 1e6:.1f} s per million frames")
    print(f"est DROID ({DROID_FRAMES:,} frames): wall {out['est_droid_wall_s'] / 60:.1f} min, peak RSS "
          f"~{m1['peak_rss_gb']:.2f} GB (the samples are capped)")  # fmt: skip
    return out


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="40k / 160k frames on a corpus built here")
    parser.add_argument("--corpus", type=Path, default=None, help="a v3.0 corpus (datafarm reference synth)")
    parser.add_argument("--sizes", default=None, help="comma-separated frame counts, smallest first")
    parser.add_argument("--phase", choices=("fit", "read"), default="fit", help="the whole fit or its read")
    args = parser.parse_args()
    sizes = tuple(int(s) for s in args.sizes.split(",")) if args.sizes else None
    run(quick=args.quick, corpus=args.corpus, sizes=sizes, phase=args.phase)
