"""Dataset readers: LeRobot v3.0 / v2.1 with DROID's and openpi's feature names, RLDS, errors, streaming."""

from __future__ import annotations

import importlib.util
import json
import logging
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from datafarm.errors import DataError
from datafarm.reference.episode import REASONS, Episode, episode_problem, resample
from datafarm.reference.readers import (
    DATAFARM_OPENPI,
    DROID_LEROBOT,
    FeatureMap,
    detect_features,
    load_info,
    read_episodes,
)
from datafarm.robot.limits import LIMITS
from tests.reference.fixtures import (
    DROID_NAMES,
    OPENPI_NAMES,
    RawEpisode,
    as_written,
    corrupt,
    make_episode,
    make_episodes,
    with_changes,
    write_lerobot_v21,
    write_lerobot_v30,
    write_rlds_droid,
)

LAYOUTS = {
    "droid-v3.0": (write_lerobot_v30, DROID_NAMES, "droid"),
    "droid-v2.1": (write_lerobot_v21, DROID_NAMES, "droid"),
    "openpi-v3.0": (write_lerobot_v30, OPENPI_NAMES, "datafarm"),
    "openpi-v2.1": (write_lerobot_v21, OPENPI_NAMES, "datafarm"),
}


def _assert_same(ep: Episode, raw: RawEpisode, prefix: str) -> None:
    assert ep.source == f"{prefix}:ep{raw.index:06d}"
    assert ep.instruction == raw.task
    np.testing.assert_array_equal(ep.joint_position, as_written(raw.joint_position))
    np.testing.assert_array_equal(ep.gripper_position, as_written(raw.gripper_position))
    np.testing.assert_array_equal(ep.timestamp, as_written(raw.timestamp))
    np.testing.assert_array_equal(ep.cartesian_position, as_written(raw.cartesian_position))  # type: ignore[arg-type]
    np.testing.assert_array_equal(ep.actions, as_written(raw.actions))  # type: ignore[arg-type]


@pytest.mark.parametrize("layout", sorted(LAYOUTS))
def test_round_trip(tmp_path: Path, layout: str) -> None:
    writer, names, prefix = LAYOUTS[layout]
    raws = make_episodes(seed=1, n=5)
    root = writer(tmp_path / "ds", raws, names=names)
    stream = read_episodes(root)
    episodes = list(stream)
    assert len(episodes) == 5
    for ep, raw in zip(episodes, raws, strict=True):
        _assert_same(ep, raw, prefix)
    assert stream.report.episodes == 5 and stream.report.num_skipped == 0
    assert stream.report.frames == sum(len(r.timestamp) for r in raws)
    assert stream.fps == 15.0


def test_detects_version_and_preset(tmp_path: Path) -> None:
    raws = make_episodes(seed=2, n=2)
    v30 = load_info(write_lerobot_v30(tmp_path / "a", raws))
    v21 = load_info(write_lerobot_v21(tmp_path / "b", raws, names=OPENPI_NAMES))
    assert (v30.version, v30.is_v3, v30.fps) == ("v3.0", True, 15.0)
    assert (v21.version, v21.is_v3) == ("v2.1", False)
    assert detect_features(v30) is DROID_LEROBOT
    assert detect_features(v21) is DATAFARM_OPENPI


def test_episodes_spanning_row_groups(tmp_path: Path) -> None:
    raws = make_episodes(seed=3, n=6, n_frames=33)
    root = write_lerobot_v30(tmp_path / "ds", raws, episodes_per_file=4, row_group_size=7)
    assert pq.ParquetFile(root / "data/chunk-000/file-000.parquet").num_row_groups > 10
    for ep, raw in zip(read_episodes(root), raws, strict=True):
        _assert_same(ep, raw, "droid")


def test_v21_fixed_size_list_columns(tmp_path: Path) -> None:
    raws = make_episodes(seed=4, n=2)
    root = write_lerobot_v21(tmp_path / "ds", raws, fixed_size_lists=True)
    for ep, raw in zip(read_episodes(root), raws, strict=True):
        _assert_same(ep, raw, "droid")


def test_custom_feature_map_and_source_prefix(tmp_path: Path) -> None:
    raws = make_episodes(seed=5, n=2)
    root = write_lerobot_v21(
        tmp_path / "ds", raws, names=OPENPI_NAMES, info_extra={"datafarm_source": "synthetic"}
    )
    assert [ep.source for ep in read_episodes(root)] == ["synthetic:ep000000", "synthetic:ep000001"]
    # Only joints and gripper, under a name chosen by the caller.
    minimal = FeatureMap("minimal", "joint_position", "gripper_position", source_prefix="mine")
    eps = list(read_episodes(root, features=minimal, source_prefix="mine"))
    assert eps[0].source == "mine:ep000000"
    assert eps[0].actions is None and eps[0].cartesian_position is None
    np.testing.assert_array_equal(eps[1].joint_position, as_written(raws[1].joint_position))


def test_optional_features_absent_from_info(tmp_path: Path) -> None:
    raws = make_episodes(seed=6, n=1)
    root = write_lerobot_v30(tmp_path / "ds", raws)
    info_path = root / "meta/info.json"
    info = json.loads(info_path.read_text())
    for key in ("observation.state.cartesian_position", "action.joint_velocity"):
        del info["features"][key]
    info_path.write_text(json.dumps(info))
    (ep,) = read_episodes(root)
    assert ep.cartesian_position is None and ep.actions is None


def test_instruction_falls_back_to_task_index(tmp_path: Path) -> None:
    raws = make_episodes(seed=7, n=3)
    root = write_lerobot_v21(tmp_path / "ds", raws)
    lines = [json.loads(x) for x in (root / "meta/episodes.jsonl").read_text().splitlines()]
    (root / "meta/episodes.jsonl").write_text(
        "\n".join(json.dumps({k: v for k, v in x.items() if k != "tasks"}) for x in lines)
    )
    assert [ep.instruction for ep in read_episodes(root)] == [r.task for r in raws]


# --- streaming -------------------------------------------------------------------------------


def test_v30_streams_file_by_file(tmp_path: Path) -> None:
    raws = make_episodes(seed=8, n=4)
    root = write_lerobot_v30(tmp_path / "ds", raws, episodes_per_file=2)
    corrupt(root / "data/chunk-000/file-001.parquet")  # holds episodes 2 and 3
    (first,) = read_episodes(root, max_episodes=1)
    _assert_same(first, raws[0], "droid")
    assert len(list(read_episodes(root, max_episodes=2))) == 2
    stream = read_episodes(root)
    assert next(stream).source == "droid:ep000000"
    with pytest.raises(DataError, match=r"file-001\.parquet: not a readable parquet file"):
        list(stream)


def test_v21_streams_file_by_file(tmp_path: Path) -> None:
    raws = make_episodes(seed=9, n=4)
    root = write_lerobot_v21(tmp_path / "ds", raws)
    corrupt(root / "data/chunk-000/episode_000002.parquet")
    assert [ep.source for ep in read_episodes(root, max_episodes=2)] == ["droid:ep000000", "droid:ep000001"]
    with pytest.raises(DataError, match=r"episode_000002\.parquet"):
        list(read_episodes(root))
    assert list(read_episodes(root, max_episodes=0)) == []


# --- validation through the readers ----------------------------------------------------------


def _bad_raws(seed: int) -> tuple[list[RawEpisode], dict[str, int]]:
    """Two good episodes and one bad episode per reason; returns (episodes, reason -> index)."""
    rng = np.random.default_rng(seed)
    eps = [make_episode(rng, i, 40) for i in range(len(REASONS) + 2)]
    bad: dict[str, int] = {}

    def spoil(reason: str, i: int, **changes: object) -> None:
        eps[i] = with_changes(eps[i], **changes)
        bad[reason] = i

    q = eps[1].joint_position.copy()
    q[3, 0] = np.inf
    spoil("non_finite", 1, joint_position=q)
    spoil("joint_count", 2, joint_position=eps[2].joint_position[:, :6])
    t = eps[3].timestamp.copy()
    t[12] = t[11]
    spoil("timestamps_not_increasing", 3, timestamp=t)
    spoil("wrong_fps", 4, timestamp=np.arange(40) / 7.5)
    short = make_episode(rng, 5, 20)
    spoil(
        "too_short",
        5,
        **{
            k: getattr(short, k)
            for k in ("joint_position", "gripper_position", "timestamp", "cartesian_position", "actions")
        },
    )
    q = eps[6].joint_position.copy()
    q[9, 1] = LIMITS.q_min[1] - 0.5
    spoil("joint_limits", 6, joint_position=q)
    g = eps[7].gripper_position.copy()
    g[2] = -0.4
    spoil("gripper_range", 7, gripper_position=g)
    assert set(bad) == set(REASONS)
    return eps, bad


def test_skip_mode_counts_each_reason(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    raws, bad = _bad_raws(seed=10)
    root = write_lerobot_v21(tmp_path / "ds", raws)
    stream = read_episodes(root, skip_invalid=True)
    with caplog.at_level(logging.INFO, logger="datafarm.reference"):
        kept = list(stream)
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert warnings == [stream.report.summary()]  # skips are announced, never silent
    assert [ep.source for ep in kept] == ["droid:ep000000", "droid:ep000008"]
    report = stream.report
    assert dict(report.counts) == {reason: 1 for reason in REASONS}
    assert sorted(report.skipped) == sorted((f"droid:ep{i:06d}", reason) for reason, i in bad.items())
    assert report.episodes == 2 and report.frames == 80
    assert all("episode_0000" in m for m in report.messages)  # each message names its file
    assert "skipped 7" in report.summary()


def test_raise_mode_names_file_episode_and_field(tmp_path: Path) -> None:
    raws, _ = _bad_raws(seed=11)
    root = write_lerobot_v21(tmp_path / "ds", raws)
    stream = read_episodes(root)
    assert next(stream).source == "droid:ep000000"
    with pytest.raises(DataError) as info:
        next(stream)
    msg = str(info.value)
    assert "episode_000001.parquet" in msg and "'droid:ep000001'" in msg
    assert "'joint_position'" in msg and "[non_finite]" in msg


def test_v30_skip_mode(tmp_path: Path) -> None:
    raws, bad = _bad_raws(seed=12)
    keep = [r for r in raws if r.index != bad["joint_count"]]  # one file holds one joint width
    root = write_lerobot_v30(tmp_path / "ds", keep, episodes_per_file=3)
    stream = read_episodes(root, skip_invalid=True)
    assert [ep.source for ep in stream] == ["droid:ep000000", "droid:ep000008"]
    assert dict(stream.report.counts) == {r: 1 for r in REASONS if r != "joint_count"}
    with pytest.raises(DataError, match=r"file-000\.parquet: episode 'droid:ep000001'.*\[non_finite\]"):
        list(read_episodes(root))


def test_declared_fps_is_used_and_30hz_resamples(tmp_path: Path) -> None:
    rng = np.random.default_rng(13)
    raws = [make_episode(rng, i, 91, fps=30.0) for i in range(2)]
    root = write_lerobot_v30(tmp_path / "ds", raws, fps=30)
    stream = read_episodes(root)
    ep30 = next(stream)
    assert stream.fps == 30.0 and ep30.num_frames == 91
    ep15 = resample(ep30, 15.0)
    assert ep15.num_frames == 46 and episode_problem(ep15, fps=15.0) is None
    np.testing.assert_allclose(ep15.joint_position, ep30.joint_position[::2], atol=1e-6)


# --- bad files -------------------------------------------------------------------------------


def test_missing_info_json(tmp_path: Path) -> None:
    (tmp_path / "empty").mkdir()
    with pytest.raises(DataError, match=r"meta/info\.json: not found"):
        read_episodes(tmp_path / "empty")
    with pytest.raises(DataError, match=r"meta/info\.json: not found"):
        read_episodes(tmp_path / "empty", fmt="lerobot")


def test_bad_info_json(tmp_path: Path) -> None:
    root = write_lerobot_v30(tmp_path / "ds", make_episodes(seed=14, n=1))
    path = root / "meta/info.json"
    info = json.loads(path.read_text())
    path.write_text(json.dumps({**info, "codebase_version": "v1.6"}))
    with pytest.raises(DataError, match=r"info\.json: field 'codebase_version' is 'v1.6'"):
        read_episodes(root)
    path.write_text(json.dumps({k: v for k, v in info.items() if k != "fps"}))
    with pytest.raises(DataError, match=r"info\.json: field 'fps' missing"):
        read_episodes(root)
    feats = {k: v for k, v in info["features"].items() if "joint_position" not in k}
    path.write_text(json.dumps({**info, "features": feats}))
    with pytest.raises(DataError, match=r"info\.json: field 'features' declares none of"):
        read_episodes(root)


def test_missing_column_names_file_and_column(tmp_path: Path) -> None:
    root = write_lerobot_v30(
        tmp_path / "ds", make_episodes(seed=15, n=2), omit_columns=["observation.state.gripper_position"]
    )
    with pytest.raises(
        DataError, match=r"file-000\.parquet: column 'observation\.state\.gripper_position' missing"
    ):
        list(read_episodes(root))


def test_wrong_shape_names_file_and_column(tmp_path: Path) -> None:
    root = write_lerobot_v21(tmp_path / "ds", make_episodes(seed=16, n=2))
    path = root / "data/chunk-000/episode_000001.parquet"
    table = pq.read_table(path)
    name = "observation.state.gripper_position"
    g2 = pa.FixedSizeListArray.from_arrays(pa.array(np.zeros(2 * table.num_rows, np.float32)), 2)
    pq.write_table(table.set_column(table.schema.get_field_index(name), name, g2), path)
    stream = read_episodes(root)
    next(stream)
    with pytest.raises(
        DataError,
        match=r"episode_000001\.parquet: column 'observation\.state\.gripper_position' has 2 values",
    ):
        next(stream)


def test_ragged_list_column(tmp_path: Path) -> None:
    root = write_lerobot_v21(tmp_path / "ds", make_episodes(seed=17, n=1))
    path = root / "data/chunk-000/episode_000000.parquet"
    table = pq.read_table(path)
    name = "observation.state.joint_position"
    rows = table.column(name).to_pylist()
    rows[5] = rows[5][:6]
    pq.write_table(
        table.set_column(table.schema.get_field_index(name), name, pa.array(rows, pa.list_(pa.float32()))),
        path,
    )
    with pytest.raises(
        DataError, match=r"column 'observation\.state\.joint_position' has rows of different lengths"
    ):
        list(read_episodes(root))


def test_metadata_disagreeing_with_data(tmp_path: Path) -> None:
    raws = make_episodes(seed=18, n=2)
    root = write_lerobot_v30(tmp_path / "ds", raws, episodes_per_file=2)
    meta_path = root / "meta/episodes/chunk-000/file-000.parquet"
    meta = pq.read_table(meta_path).to_pylist()
    meta[1]["length"] += 1
    pq.write_table(pa.Table.from_pylist(meta), meta_path)
    with pytest.raises(DataError, match=r"'droid:ep000001' has 43 frames, its metadata says 44"):
        list(read_episodes(root))
    meta[1]["length"] -= 1
    meta.append({**meta[1], "episode_index": 7})
    pq.write_table(pa.Table.from_pylist(meta), meta_path)
    with pytest.raises(
        DataError, match=r"file-000\.parquet: episode 7 is listed in meta/episodes but has no rows"
    ):
        list(read_episodes(root))


# --- RLDS ------------------------------------------------------------------------------------


def _has(module: str) -> bool:
    return importlib.util.find_spec(module) is not None


@pytest.mark.skipif(_has("tensorflow_datasets") and _has("tensorflow"), reason="the RLDS extra is installed")
def test_rlds_without_the_extra_is_a_clear_error(tmp_path: Path) -> None:
    rlds = tmp_path / "droid" / "1.0.1"
    rlds.mkdir(parents=True)
    (rlds / "dataset_info.json").write_text("{}")
    (rlds / "features.json").write_text("{}")
    stream = read_episodes(
        tmp_path / "droid"
    )  # auto-detected RLDS (its version folder); imports on first read
    with pytest.raises(DataError, match=r"optional extra .*pip install tensorflow-datasets"):
        next(stream)


def test_rlds_round_trip(tmp_path: Path) -> None:
    pytest.importorskip("tensorflow_datasets")
    pytest.importorskip("tensorflow")  # tfds needs it to write and read tfrecords
    raws = make_episodes(seed=19, n=3)
    path = write_rlds_droid(tmp_path / "tfds", raws)
    episodes = list(read_episodes(path))
    assert len(episodes) == 3
    for ep, raw in zip(episodes, raws, strict=True):
        assert ep.source == f"droid_rlds:ep{raw.index:06d}" and ep.instruction == raw.task
        np.testing.assert_allclose(ep.joint_position, raw.joint_position)
        np.testing.assert_allclose(ep.gripper_position, raw.gripper_position)
        np.testing.assert_allclose(ep.timestamp, np.arange(len(raw.timestamp)) / 15.0)
        np.testing.assert_allclose(ep.actions, raw.actions)  # type: ignore[arg-type]
