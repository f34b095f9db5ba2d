"""Output folders and resuming of the LeRobot writer: what it refuses (a file, another tool's
dataset, a folder of other files, `overwrite` of anything datafarm did not write) and that a
dataset resumed after an interrupted commit is byte for byte the uninterrupted one."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from datafarm.errors import DataError, OutputError
from datafarm.export.lerobot import DatasetSpec, LeRobotWriter, dataset_kind
from datafarm.reference.readers import read_episodes
from tests.export.test_lerobot import make_episode, tiny_images

KEYS = ("wrist_image_left",)


def _spec(version: str) -> DatasetSpec:
    return DatasetSpec(version=version, image_keys=KEYS, image_shape=(6, 8, 3), episodes_per_file=2)  # type: ignore[arg-type]


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def _add(writer: LeRobotWriter, k: int) -> None:
    rng = np.random.default_rng(k)  # episode k is the same whichever run writes it
    writer.add_episode(make_episode(rng, k, task=f"task {k % 2}"), tiny_images(rng, 40, KEYS))


@pytest.mark.parametrize("version", ["v2.1", "v3.0"])
def test_resume_after_an_interrupted_commit_writes_the_uninterrupted_dataset(
    tmp_path: Path, version: str
) -> None:
    """Episodes 0-4 in one run, against 0-2, then a commit of 3 cut before info.json (every other
    file of it written: the worst place), then a resumed writer adding 3 and 4."""
    whole = tmp_path / "whole"
    writer = LeRobotWriter(whole, _spec(version), provenance={"run": 1})
    for k in range(5):
        _add(writer, k)
    cut = tmp_path / "cut"
    writer = LeRobotWriter(cut, _spec(version), provenance={"run": 1})
    for k in range(3):
        _add(writer, k)
    info_after_3 = (cut / "meta" / "info.json").read_bytes()
    _add(writer, 3)
    (cut / "meta" / "info.json").write_bytes(info_after_3)  # the interrupted commit of episode 3
    assert len(list(read_episodes(cut))) >= 3
    resumed = LeRobotWriter(cut, _spec(version), provenance={"run": 1}, resume=True)
    assert resumed.total_episodes == 3
    for k in (3, 4):
        _add(resumed, k)
    assert _files(cut) == _files(whole)
    eps = list(read_episodes(cut))
    assert [e.num_frames for e in eps] == [40] * 5


def test_resume_keeps_only_committed_episodes(tmp_path: Path) -> None:
    """Resumed after the cut commit and not written to: 3 episodes, the orphan data file gone."""
    root = tmp_path / "d"
    writer = LeRobotWriter(root, _spec("v2.1"))
    for k in range(2):
        _add(writer, k)
    info = (root / "meta" / "info.json").read_bytes()
    _add(writer, 2)
    (root / "meta" / "info.json").write_bytes(info)
    resumed = LeRobotWriter(root, _spec("v2.1"), resume=True)
    assert resumed.total_episodes == 2
    assert sorted(p.name for p in (root / "data" / "chunk-000").iterdir()) == [
        "episode_000000.parquet",
        "episode_000001.parquet",
    ]
    assert len(list(read_episodes(root))) == 2
    with pytest.raises(DataError, match="field 'features' differs"):
        LeRobotWriter(root, DatasetSpec(version="v2.1"), resume=True)


def test_output_folders_that_are_refused(tmp_path: Path) -> None:
    a_file = tmp_path / "file.txt"
    a_file.write_text("x")
    with pytest.raises(OutputError, match="is a file"):
        LeRobotWriter(a_file)
    with pytest.raises(OutputError, match=r"file.txt is a file, not a folder"):
        LeRobotWriter(a_file / "sub")
    user = tmp_path / "user"
    user.mkdir()
    (user / "notes.md").write_text("mine")
    for overwrite in (False, True):
        with pytest.raises(OutputError, match=r"not empty and holds no dataset \(found notes.md\)"):
            LeRobotWriter(user, overwrite=overwrite)
    assert (user / "notes.md").read_text() == "mine"
    foreign = tmp_path / "foreign"
    LeRobotWriter(foreign)
    (foreign / "meta" / "datafarm.json").unlink()  # as another tool writes it
    with pytest.raises(OutputError, match="datafarm did not write"):
        LeRobotWriter(foreign, overwrite=True)
    assert dataset_kind(foreign) == "foreign"
    ours = tmp_path / "ours"
    LeRobotWriter(ours)
    with pytest.raises(DataError, match="already holds a dataset"):
        LeRobotWriter(ours)
    LeRobotWriter(ours, overwrite=True)
    empty = tmp_path / "empty"
    (empty / "meta").mkdir(parents=True)
    (empty / "meta" / ".info.json.tmp").write_text("{")  # an interrupted first write
    assert dataset_kind(empty) == "new"
    LeRobotWriter(empty)
    shutil.rmtree(empty)
