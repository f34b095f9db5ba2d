"""LeRobot v2.1 / v3.0 writer: layout, field names, statistics, images, round trips, atomic commits."""

from __future__ import annotations

import io
import json
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from PIL import Image

from datafarm.errors import DataError, InputError
from datafarm.export.lerobot import DatasetSpec, LeRobotWriter, aggregate_stats
from datafarm.reference.episode import Episode
from datafarm.reference.readers import read_episodes
from datafarm.robot import HOME

T_FRAMES = 40  # > 2 s at 15 Hz, the readers' minimum duration


def make_episode(
    rng: np.random.Generator, index: int, task: str = "pick up the cup", frames: int = T_FRAMES
) -> Episode:
    """A small smooth joint trajectory near HOME with DROID-convention actions."""
    q = HOME + np.cumsum(rng.normal(0.0, 0.01, (frames, 7)), axis=0)  # (T, 7)
    g = np.clip(np.linspace(-0.5, 1.5, frames), 0.0, 1.0)
    vel = np.clip(np.diff(q, axis=0, append=q[-1:] + (q[-1:] - q[-2:-1])) / 0.2, -1, 1)
    return Episode(
        joint_position=q,
        gripper_position=g,
        timestamp=np.arange(frames) / 15.0,
        instruction=task,
        source=f"test:ep{index:06d}",
        cartesian_position=rng.normal(0.0, 0.3, (frames, 6)),
        actions=np.concatenate([vel, (g > 0.5)[:, None].astype(float)], axis=1),
    )


def tiny_images(rng: np.random.Generator, frames: int, keys: tuple[str, ...]) -> dict[str, np.ndarray]:
    return {k: rng.integers(0, 256, (frames, 6, 8, 3), dtype=np.uint8) for k in keys}


def test_v21_layout_matches_openpi_droid(tmp_path: Path, rng: np.random.Generator) -> None:
    eps = [make_episode(rng, i, task=["pick up the cup", "wipe the table"][i % 2]) for i in range(3)]
    w = LeRobotWriter(tmp_path, DatasetSpec(version="v2.1", cartesian=True, source_prefix="synthetic"))
    assert w.add_episodes(eps[:2]) == [0, 1]
    assert w.add_episode(eps[2]) == 2

    info = json.loads((tmp_path / "meta/info.json").read_text())
    assert info["codebase_version"] == "v2.1" and info["fps"] == 15 and info["robot_type"] == "panda"
    assert (info["total_episodes"], info["total_frames"], info["total_tasks"]) == (3, 3 * T_FRAMES, 2)
    assert info["chunks_size"] == 1000 and info["total_chunks"] == 1 and info["splits"] == {"train": "0:3"}
    assert info["data_path"] == "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"
    assert info["video_path"] is None
    feats = info["features"]
    assert feats["joint_position"] == {"dtype": "float32", "shape": [7], "names": ["joint_position"]}
    assert feats["gripper_position"] == {"dtype": "float32", "shape": [1], "names": ["gripper_position"]}
    assert feats["actions"] == {"dtype": "float32", "shape": [8], "names": ["actions"]}
    for key in ("timestamp", "frame_index", "episode_index", "index", "task_index"):
        assert feats[key]["shape"] == [1]

    lines = (tmp_path / "meta/episodes.jsonl").read_text().splitlines()
    assert [json.loads(x) for x in lines] == [
        {"episode_index": i, "tasks": [eps[i].instruction], "length": T_FRAMES} for i in range(3)
    ]
    tasks = [json.loads(x) for x in (tmp_path / "meta/tasks.jsonl").read_text().splitlines()]
    assert tasks == [
        {"task_index": 0, "task": "pick up the cup"},
        {"task_index": 1, "task": "wipe the table"},
    ]

    table = pq.read_table(tmp_path / "data/chunk-000/episode_000002.parquet")
    assert table.column_names == [
        "joint_position", "gripper_position", "actions", "cartesian_position",
        "timestamp", "frame_index", "episode_index", "index", "task_index",
    ]  # fmt: skip
    assert str(table.schema.field("joint_position").type) == "fixed_size_list<element: float>[7]"
    assert str(table.schema.field("gripper_position").type) == "float"
    assert table.column("index").to_pylist() == list(range(2 * T_FRAMES, 3 * T_FRAMES))
    assert table.column("task_index").to_pylist() == [0] * T_FRAMES
    np.testing.assert_allclose(table.column("timestamp").to_numpy(), np.arange(T_FRAMES) / 15, atol=1e-6)
    hf = json.loads(table.schema.metadata[b"huggingface"])["info"]["features"]
    assert hf["actions"] == {
        "feature": {"dtype": "float32", "_type": "Value"},
        "length": 8,
        "_type": "Sequence",
    }
    assert hf["gripper_position"] == {"dtype": "float32", "_type": "Value"}


def test_v21_statistics_are_lerobots(tmp_path: Path, rng: np.random.Generator) -> None:
    eps = [make_episode(rng, i) for i in range(2)]
    LeRobotWriter(tmp_path, DatasetSpec()).add_episodes(eps)
    rows = [json.loads(x) for x in (tmp_path / "meta/episodes_stats.jsonl").read_text().splitlines()]
    assert [r["episode_index"] for r in rows] == [0, 1]
    st = rows[1]["stats"]
    q = eps[1].joint_position.astype(np.float32).astype(np.float64)
    np.testing.assert_allclose(st["joint_position"]["mean"], q.mean(0), rtol=1e-9)
    np.testing.assert_allclose(st["joint_position"]["std"], q.std(0), rtol=1e-9)
    np.testing.assert_allclose(st["joint_position"]["min"], q.min(0))
    assert st["joint_position"]["count"] == [T_FRAMES]
    assert len(st["gripper_position"]["mean"]) == 1  # shape (1,), as lerobot's keepdims
    assert st["index"]["min"] == [T_FRAMES] and st["index"]["max"] == [2 * T_FRAMES - 1]
    assert set(st) == set(json.loads((tmp_path / "meta/info.json").read_text())["features"])


def test_round_trip_through_the_readers(tmp_path: Path, rng: np.random.Generator) -> None:
    eps = [make_episode(rng, i) for i in range(3)]
    for version in ("v2.1", "v3.0"):
        root = tmp_path / version
        spec = DatasetSpec(version=version, cartesian=True, episodes_per_file=2, source_prefix="synthetic")  # type: ignore[arg-type]
        LeRobotWriter(root, spec).add_episodes(eps)
        back = list(read_episodes(root))
        assert [b.source for b in back] == ["synthetic:ep000000", "synthetic:ep000001", "synthetic:ep000002"]
        for a, b in zip(eps, back, strict=True):
            np.testing.assert_allclose(b.joint_position, a.joint_position, atol=1e-6)
            np.testing.assert_allclose(b.gripper_position, a.gripper_position, atol=1e-6)
            np.testing.assert_allclose(b.actions, a.actions, atol=1e-6)
            np.testing.assert_allclose(b.cartesian_position, a.cartesian_position, atol=1e-6)
            np.testing.assert_allclose(b.timestamp, a.timestamp, atol=1e-6)
            assert b.instruction == a.instruction


def test_v30_layout(tmp_path: Path, rng: np.random.Generator) -> None:
    eps = [make_episode(rng, i, task=f"task {i % 2}") for i in range(5)]
    w = LeRobotWriter(tmp_path, DatasetSpec(version="v3.0", episodes_per_file=2))
    w.add_episodes(eps[:3])
    w.add_episodes(eps[3:])
    info = json.loads((tmp_path / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["total_episodes"] == 5 and info["total_tasks"] == 2
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    files = sorted(p.name for p in (tmp_path / "data/chunk-000").iterdir())
    assert files == ["file-000.parquet", "file-001.parquet", "file-002.parquet"]
    data = pq.read_table(tmp_path / "data/chunk-000/file-001.parquet")
    assert sorted(set(data.column("episode_index").to_pylist())) == [2, 3]
    meta = pq.read_table(tmp_path / "meta/episodes/chunk-000/file-001.parquet").to_pylist()
    assert [m["episode_index"] for m in meta] == [2, 3]
    assert meta[0]["data/file_index"] == 1 and meta[0]["meta/episodes/file_index"] == 1
    assert (meta[0]["dataset_from_index"], meta[0]["dataset_to_index"]) == (2 * T_FRAMES, 3 * T_FRAMES)
    assert meta[1]["tasks"] == ["task 1"] and meta[1]["stats/joint_position/count"] == [T_FRAMES]
    tasks = pq.read_table(tmp_path / "meta/tasks.parquet")
    assert json.loads(tasks.schema.metadata[b"pandas"])["index_columns"] == ["task"]
    assert dict(
        zip(tasks.column("task").to_pylist(), tasks.column("task_index").to_pylist(), strict=True)
    ) == {
        "task 0": 0,
        "task 1": 1,
    }
    stats = json.loads((tmp_path / "meta/stats.json").read_text())
    q = np.concatenate([e.joint_position for e in eps]).astype(np.float32).astype(np.float64)
    np.testing.assert_allclose(stats["joint_position"]["mean"], q.mean(0), rtol=1e-9)
    np.testing.assert_allclose(stats["joint_position"]["std"], q.std(0), rtol=1e-7)
    assert stats["joint_position"]["count"] == [5 * T_FRAMES]


def test_images_are_png_structs(tmp_path: Path, rng: np.random.Generator) -> None:
    keys = ("exterior_image_1_left", "wrist_image_left")
    spec = DatasetSpec(image_keys=keys, image_shape=(6, 8, 3))
    ep = make_episode(rng, 0)
    images = tiny_images(rng, T_FRAMES, keys)
    LeRobotWriter(tmp_path, spec).add_episode(ep, images)
    info = json.loads((tmp_path / "meta/info.json").read_text())
    assert info["features"]["wrist_image_left"] == {
        "dtype": "image",
        "shape": [6, 8, 3],
        "names": ["height", "width", "channel"],
    }
    table = pq.read_table(tmp_path / "data/chunk-000/episode_000000.parquet")
    assert table.column_names[:2] == list(keys)
    cell = table.column("wrist_image_left")[5].as_py()
    assert cell["path"] == "frame_000005.png" and cell["bytes"][:4] == b"\x89PNG"
    np.testing.assert_array_equal(
        np.asarray(Image.open(io.BytesIO(cell["bytes"]))), images["wrist_image_left"][5]
    )
    hf = json.loads(table.schema.metadata[b"huggingface"])["info"]["features"]
    assert hf["wrist_image_left"] == {"_type": "Image"}
    st = json.loads((tmp_path / "meta/episodes_stats.jsonl").read_text())["stats"]["wrist_image_left"]
    assert np.asarray(st["mean"]).shape == (3, 1, 1)
    expected = images["wrist_image_left"].reshape(-1, 3).mean(0) / 255.0
    np.testing.assert_allclose(np.asarray(st["mean"])[:, 0, 0], expected, rtol=1e-9)


def test_bad_input_is_rejected_with_the_field(tmp_path: Path, rng: np.random.Generator) -> None:
    w = LeRobotWriter(tmp_path / "a", DatasetSpec(image_keys=("wrist_image_left",), image_shape=(6, 8, 3)))
    ep = make_episode(rng, 0)
    with pytest.raises(InputError, match="wrist_image_left"):
        w.add_episode(ep, {"wrist_image_left": np.zeros((T_FRAMES, 6, 9, 3), np.uint8)})
    with pytest.raises(InputError, match="images"):
        w.add_episode(ep)
    w2 = LeRobotWriter(tmp_path / "b")
    late = Episode(
        ep.joint_position, ep.gripper_position, ep.timestamp * 1.01, actions=ep.actions, source="x"
    )
    with pytest.raises(InputError, match="'timestamp' at frame"):
        w2.add_episode(late)
    assert w2.total_episodes == 0
    with pytest.raises(DataError, match="already holds a dataset"):
        LeRobotWriter(tmp_path / "b")
    LeRobotWriter(tmp_path / "b", overwrite=True)


def test_aggregate_stats_equals_pooled(rng: np.random.Generator) -> None:
    parts = [rng.normal(i, 1 + i, (n, 3)) for i, n in enumerate((5, 17, 40))]
    per = [
        {
            "x": {
                "min": p.min(0),
                "max": p.max(0),
                "mean": p.mean(0),
                "std": p.std(0),
                "count": np.array([len(p)]),
            }
        }
        for p in parts
    ]
    agg = aggregate_stats(per)["x"]
    allx = np.concatenate(parts)
    np.testing.assert_allclose(agg["mean"], allx.mean(0))
    np.testing.assert_allclose(agg["std"], allx.std(0))
    np.testing.assert_allclose(agg["min"], allx.min(0))
    assert agg["count"].tolist() == [62]


CRASH_SCRIPT = """
import os, sys
import numpy as np
sys.path.insert(0, {repo!r})
from tests.export.test_lerobot import make_episode
import datafarm.export.lerobot as lr

rng = np.random.default_rng(0)
w = lr.LeRobotWriter({root!r}, lr.DatasetSpec(version={version!r}, episodes_per_file=5))
w.add_episodes([make_episode(rng, 0), make_episode(rng, 1)])
real = lr._atomic_bytes

def crashing(path, data):
    # die half-way through writing the third episode's data file, like a killed process
    if "data" in path.parts:
        tmp = lr._tmp_path(path)
        with open(tmp, "wb") as fh:
            fh.write(data[: len(data) // 2])
        os._exit(3)
    real(path, data)

lr._atomic_bytes = crashing
w.add_episode(make_episode(rng, 2))
"""


@pytest.mark.parametrize("version", ["v2.1", "v3.0"])
def test_crash_mid_episode_keeps_earlier_episodes(tmp_path: Path, version: str) -> None:
    root = tmp_path / "ds"
    repo = str(Path(__file__).resolve().parents[2])
    script = textwrap.dedent(CRASH_SCRIPT.format(repo=repo, root=str(root), version=version))
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 3, proc.stderr
    assert list(root.rglob(".*.tmp")), "the crash should have left a partial temporary file"
    back = list(read_episodes(root))
    assert [e.num_frames for e in back] == [T_FRAMES, T_FRAMES]
    rng = np.random.default_rng(0)
    for i, e in enumerate(back):
        np.testing.assert_allclose(e.joint_position, make_episode(rng, i).joint_position, atol=1e-6)
    assert json.loads((root / "meta/info.json").read_text())["total_episodes"] == 2
