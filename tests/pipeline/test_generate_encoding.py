"""`generate` with its images encoded in a background thread: the same dataset, errors raised.

The attempts are faked (a synthetic successful recording per seed, no planning) so that the
run's writing path, the part this checks, runs in a second.
"""

from __future__ import annotations

import importlib
import threading
from pathlib import Path

import numpy as np
import pytest

from datafarm.errors import DataError, InputError
from datafarm.export.lerobot import prepare_episode
from datafarm.reference.episode import Episode
from datafarm.sim.recorder import IMAGE_FEATURES

gen = importlib.import_module("datafarm.pipeline.generate")  # the package re-exports `generate`
T = 12


def _fake_attempt(bad_dtype: bool = False):
    def attempt(task, seed, spec, images, hooks, mode="raw", model=None, execution=None, encoder=None):
        rng = np.random.default_rng(seed)
        if seed % 2:  # odd seeds fail, so commits interleave with failures
            return gen.AttemptOutcome(
                gen.AttemptRecord(seed, "rubric failure", "fake", gen._stage_times(0, None, 0))
            )
        ep = Episode(
            joint_position=rng.normal(size=(T, 7)), gripper_position=rng.random(T),
            timestamp=np.arange(T) / 15.0, instruction="fake", source=f"fake:{seed}",
            cartesian_position=rng.normal(size=(T, 6)), actions=rng.normal(size=(T, 8)),
        )  # fmt: skip
        dtype = np.int16 if bad_dtype else np.uint8
        imgs = {k: rng.integers(0, 256, size=(T, 180, 320, 3)).astype(dtype) for k in IMAGE_FEATURES.values()}
        record = gen.AttemptRecord(seed, "success", "", gen._stage_times(0.0, None, 0.0), T)
        return gen.encode_outcome(record, ep, imgs, spec, {"seed": seed}, encoder)

    return attempt


def _files(root: Path) -> dict[str, bytes]:
    skip = {"generate_log.jsonl"}  # holds wall times
    return {
        str(p.relative_to(root)): p.read_bytes()
        for p in sorted(root.rglob("*"))
        if p.is_file() and p.name not in skip
    }


@pytest.mark.parametrize("fmt", ["v21", "v30", "openpi", "lerobot"])
def test_background_encoding_writes_the_same_bytes(tmp_path: Path, monkeypatch, fmt: str) -> None:
    monkeypatch.setattr(gen, "attempt", _fake_attempt())
    threads: list[str] = []

    def prepare(*args):
        threads.append(threading.current_thread().name)
        return prepare_episode(*args)

    monkeypatch.setattr(gen, "prepare_episode", prepare)
    files, seen, where = {}, {}, {}
    for background in (False, True):
        threads.clear()
        root = tmp_path / f"bg{background}"
        calls: list[tuple[int, int, int]] = []
        summary = gen.generate(
            "plate", n=3, seed=0, out=root, fmt=fmt, background_encoding=background,
            progress=lambda s, a, r, calls=calls: calls.append((s, a, r.seed)),
        )  # fmt: skip
        assert summary.successes == 3 and summary.failures == {"rubric failure": 2}
        assert [r.episode_index for r in summary.attempts] == [0, None, 1, None, 2]
        assert all(r.seconds["write"] > 0 for r in summary.attempts if r.outcome == "success")
        files[background], seen[background], where[background] = _files(root), calls, set(threads)
    assert files[True].keys() == files[False].keys() and any("parquet" in k for k in files[True])
    for name, data in files[False].items():
        assert files[True][name] == data, name
    assert where[False] == {"MainThread"} and len(where[True]) == 1
    assert next(iter(where[True])).startswith("datafarm-encode")
    assert seen[True] == seen[False] == [(1, 1, 0), (1, 2, 1), (2, 3, 2), (2, 4, 3), (3, 5, 4)]


def test_an_error_in_the_encoder_thread_is_raised_as_it_is(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setattr(gen, "attempt", _fake_attempt(bad_dtype=True))
    with pytest.raises(InputError, match="must be uint8"):
        gen.generate("plate", n=2, seed=0, out=tmp_path / "d")


def test_an_unexpected_encoder_error_becomes_a_one_line_data_error(tmp_path: Path, monkeypatch) -> None:
    def broken(*args, **kwargs):
        raise RuntimeError("disk on fire")

    monkeypatch.setattr(gen, "attempt", _fake_attempt())
    monkeypatch.setattr(gen, "prepare_episode", broken)
    with pytest.raises(DataError, match=r"^seed 0: encoding its episode failed: RuntimeError: disk on fire$"):
        gen.generate("plate", n=2, seed=0, out=tmp_path / "d")
