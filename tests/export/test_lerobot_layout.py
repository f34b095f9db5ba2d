"""The "lerobot" format (LeRobot v3.0, LeRobot's DROID names, mp4 video, quantile statistics)
and the "openpi" format's info.json, against hand-computed values and rendered frames."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from datafarm.errors import ConfigError
from datafarm.export.formats import openpi_camera_warning, spec_for
from datafarm.export.lerobot import (
    IMAGE_KEYS,
    QUANTILES,
    DatasetSpec,
    LeRobotWriter,
    _image_stats,
    aggregate_stats,
)
from datafarm.export.video import MAX_MEAN_ABS_ERROR, MIN_PSNR_DB, VideoConfig, decode_mp4, frame_error
from datafarm.reference.readers import read_episodes
from tests.export.test_lerobot import make_episode

T = 36  # frames per episode (> 2 s at 15 Hz, the readers' minimum)
LEROBOT_CAMERAS = ("exterior_1_left", "exterior_2_left", "wrist_left")


@pytest.fixture(scope="module")
def rendered() -> dict[str, np.ndarray]:
    """T frames of each station camera (180 x 320), the arm moving: openpi key -> (T, H, W, 3)."""
    import mujoco

    from datafarm.sim.recorder import IMAGE_FEATURES
    from datafarm.sim.render import CameraRenderer
    from datafarm.sim.station import Station
    from datafarm.tasks.scenes import sample_scene

    station = Station(sample_scene("sort", 0).objects)
    q0 = station.data.qpos[:7].copy()
    frames: list[dict[str, np.ndarray]] = []
    with CameraRenderer(station.model) as renderer:
        for i in range(T):
            station.data.qpos[:7] = q0 + 0.3 * np.sin(0.05 * i + np.arange(7))
            mujoco.mj_forward(station.model, station.data)
            frames.append(renderer.render(station.data))
    return {IMAGE_FEATURES[c]: np.stack([f[c] for f in frames]) for c in frames[0]}


def _write_lerobot(root: Path, rendered: dict[str, np.ndarray], n: int = 2) -> list:
    rng = np.random.default_rng(0)
    eps = [
        make_episode(rng, i, task=["put the toy on the plate", "pack the tray"][i % 2], frames=T)
        for i in range(n)
    ]
    spec = spec_for("lerobot", IMAGE_KEYS, source_prefix="datafarm")
    imgs = [{k: np.roll(v, i, axis=0) for k, v in rendered.items()} for i in range(n)]
    LeRobotWriter(root, spec, provenance={"task": "plate"}).add_episodes(eps, imgs)
    return eps


def test_lerobot_info_names_and_videos(tmp_path: Path, rendered: dict[str, np.ndarray]) -> None:
    _write_lerobot(tmp_path, rendered)
    info = json.loads((tmp_path / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["fps"] == 15
    assert not {"datafarm_source", "total_chunks", "total_videos"} & set(info)
    assert info["video_path"] == "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
    feats = info["features"]
    cams = [f"observation.images.{c}" for c in LEROBOT_CAMERAS]
    assert list(feats)[:3] == cams
    for key in cams:
        assert feats[key]["dtype"] == "video" and feats[key]["shape"] == [180, 320, 3]
        assert feats[key]["info"]["video.codec"] == "h264" and feats[key]["info"]["video.fps"] == 15
        assert "fps" not in feats[key]
    vectors = {
        "observation.state": 8,
        "observation.state.joint_position": 7,
        "observation.state.gripper_position": 1,
        "observation.state.cartesian_position": 6,
        "action": 8,
        "action.joint_position": 7,
        "action.joint_velocity": 7,
        "action.gripper_position": 1,
    }
    for key, width in vectors.items():
        assert feats[key]["shape"] == [width] and feats[key]["fps"] == 15, key
    assert feats["action"]["names"] == {"axes": [f"joint_{i}" for i in range(7)] + ["gripper"]}
    for ep in (0, 1):
        for key in cams:
            assert (tmp_path / f"videos/{key}/chunk-000/file-{ep:03d}.mp4").is_file()
    rows = pq.read_table(tmp_path / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert [r[f"videos/{cams[2]}/file_index"] for r in rows] == [0, 1]
    assert [r[f"videos/{cams[2]}/to_timestamp"] for r in rows] == [T / 15, T / 15]
    data = pq.read_table(tmp_path / "data/chunk-000/file-000.parquet")
    assert not set(cams) & set(data.column_names)  # the frames live in the mp4 files only
    card = (tmp_path / "README.md").read_text()
    prov = json.loads((tmp_path / "meta/datafarm.json").read_text())
    assert prov["source"] == "datafarm" and prov["task"] == "plate"
    for key in vectors:
        assert f"`{key}`" in card and key in prov["feature_meanings"]
    assert "pi0.5-DROID" in prov["feature_meanings"]["action.joint_velocity"]


def test_lerobot_vectors_state_and_commanded_positions(
    tmp_path: Path, rendered: dict[str, np.ndarray]
) -> None:
    eps = _write_lerobot(tmp_path, rendered)
    data = pq.read_table(tmp_path / "data/chunk-000/file-000.parquet").to_pydict()
    ep = eps[0]
    col = {k: np.asarray(v[:T], dtype=np.float64) for k, v in data.items()}
    q, g = ep.joint_position.astype(np.float32), ep.gripper_position.astype(np.float32)
    np.testing.assert_array_equal(col["observation.state"], np.concatenate([q, g[:, None]], axis=1))
    np.testing.assert_array_equal(col["action.joint_velocity"], ep.actions[:, :7].astype(np.float32))
    np.testing.assert_array_equal(col["action.gripper_position"], ep.actions[:, 7].astype(np.float32))
    # make_episode's velocities are (q_next - q) / 0.2 (none reaches 1): the commanded positions
    # are the next frame's measured ones
    np.testing.assert_allclose(col["action.joint_position"][:-1], ep.joint_position[1:], atol=1e-6)
    np.testing.assert_array_equal(col["action"][:, :7], col["action.joint_position"])
    np.testing.assert_array_equal(col["action"][:, 7], col["action.gripper_position"])


def test_lerobot_quantile_statistics(tmp_path: Path, rendered: dict[str, np.ndarray]) -> None:
    eps = _write_lerobot(tmp_path, rendered)
    names = ["q01", "q10", "q50", "q90", "q99"]
    rows = pq.read_table(tmp_path / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    stats = json.loads((tmp_path / "meta/stats.json").read_text())
    for i, ep in enumerate(eps):
        for name, q in zip(names, QUANTILES, strict=True):
            ref = np.quantile(ep.joint_position.astype(np.float32).astype(np.float64), q, axis=0)
            vel = np.quantile(ep.actions[:, :7].astype(np.float32), q, axis=0)
            np.testing.assert_allclose(rows[i][f"stats/action.joint_velocity/{name}"], vel, rtol=1e-6)
            np.testing.assert_allclose(
                rows[i][f"stats/observation.state.joint_position/{name}"], ref, rtol=1e-12
            )
    for name in names:  # LeRobot's envelope: min over episodes below the median, max above
        per = np.array([r[f"stats/observation.state/{name}"] for r in rows])
        agg = per.min(axis=0) if int(name[1:]) <= 50 else per.max(axis=0)
        np.testing.assert_array_equal(stats["observation.state"][name], agg)
        assert np.asarray(stats["observation.images.wrist_left"][name]).shape == (3, 1, 1)


def test_image_quantiles_match_numpy() -> None:
    rng = np.random.default_rng(3)
    images = rng.integers(0, 256, (150, 9, 11, 3)).astype(np.uint8)
    images[..., 1] //= 7  # a skewed channel
    stats = _image_stats(images, QUANTILES)
    idx = np.round(np.linspace(0, 149, 100)).astype(int)  # lerobot's sample: 100 of 150
    x = images[idx].reshape(-1, 3).astype(np.float64) / 255
    for q in QUANTILES:
        key = f"q{round(q * 100):02d}"
        np.testing.assert_allclose(stats[key].ravel(), np.quantile(x, q, axis=0), rtol=0, atol=1e-15)


def test_aggregate_quantiles_envelope() -> None:
    def part(q01: float, q99: float, n: int) -> dict:
        one = np.array([1.0])
        return {"x": {"min": one, "max": one, "mean": one, "std": one, "count": np.array([n]),
                      "q01": np.array([q01]), "q99": np.array([q99])}}  # fmt: skip

    agg = aggregate_stats([part(0.2, 0.9, 10), part(-0.1, 0.7, 30)])["x"]
    assert agg["q01"].tolist() == [-0.1] and agg["q99"].tolist() == [0.9]


def test_decoded_video_within_stated_error(tmp_path: Path, rendered: dict[str, np.ndarray]) -> None:
    _write_lerobot(tmp_path, rendered, n=1)
    for key, cam in zip(IMAGE_KEYS, LEROBOT_CAMERAS, strict=True):
        back = decode_mp4(str(tmp_path / f"videos/observation.images.{cam}/chunk-000/file-000.mp4"))
        assert back.shape == rendered[key].shape
        mae, psnr = frame_error(back, rendered[key])
        assert mae <= MAX_MEAN_ABS_ERROR and psnr >= MIN_PSNR_DB, (cam, mae, psnr)
        # each decoded frame is nearest its own rendered frame (order and count kept)
        err = [[np.mean(np.abs(back[i].astype(int) - rendered[key][j])) for j in (i - 1, i, i + 1)]
               for i in range(1, T - 1)]  # fmt: skip
        assert all(int(np.argmin(e)) == 1 for e in err), cam


def test_lerobot_dataset_reads_back(tmp_path: Path, rendered: dict[str, np.ndarray]) -> None:
    eps = _write_lerobot(tmp_path, rendered)
    back = list(read_episodes(tmp_path))
    assert [b.source for b in back] == ["datafarm:ep000000", "datafarm:ep000001"]
    for a, b in zip(eps, back, strict=True):
        np.testing.assert_allclose(b.joint_position, a.joint_position, atol=1e-6)
        np.testing.assert_allclose(b.actions, a.actions, atol=1e-6)
        assert b.instruction == a.instruction


def test_lerobot_resume_drops_an_interrupted_commits_videos(
    tmp_path: Path, rendered: dict[str, np.ndarray]
) -> None:
    _write_lerobot(tmp_path / "a", rendered, n=1)
    stray = tmp_path / "a/videos/observation.images.wrist_left/chunk-000/file-001.mp4"
    stray.write_bytes(b"half")  # an episode whose metadata never committed
    spec = spec_for("lerobot", IMAGE_KEYS, source_prefix="datafarm")
    w = LeRobotWriter(tmp_path / "a", spec, resume=True)
    assert w.total_episodes == 1 and not stray.exists()


def test_openpi_info_keeps_v21_fields_only(tmp_path: Path) -> None:
    spec = spec_for("openpi", (), source_prefix="datafarm")
    assert (spec.version, spec.naming, spec.video, spec.quantiles) == ("v2.1", "openpi", None, ())
    LeRobotWriter(tmp_path, spec).add_episode(make_episode(np.random.default_rng(1), 0, frames=T))
    info = json.loads((tmp_path / "meta/info.json").read_text())
    assert info["total_chunks"] == 1 and info["total_videos"] == 0 and "datafarm_source" not in info
    assert "fps" not in info["features"]["actions"] and not (tmp_path / "README.md").exists()
    assert json.loads((tmp_path / "meta/datafarm.json").read_text())["source"] == "datafarm"


def test_spec_errors() -> None:
    with pytest.raises(ConfigError, match=r"v3\.0 only"):
        DatasetSpec(version="v2.1", naming="lerobot")
    with pytest.raises(ConfigError, match=r"v3\.0 only"):
        DatasetSpec(version="v2.1", video=VideoConfig())
    with pytest.raises(ConfigError, match="no encoder 'libnothing'"):
        VideoConfig(codec="libnothing")
    with pytest.raises(ConfigError, match="crf"):
        VideoConfig(crf=99)


def test_openpi_camera_warning() -> None:
    msg = openpi_camera_warning("openpi", (), "out/ds")
    assert msg is not None and "exterior_image_2_left" in msg and "out/ds" in msg
    assert openpi_camera_warning("openpi", IMAGE_KEYS[:2], "x") is not None
    assert openpi_camera_warning("openpi", IMAGE_KEYS, "x") is None
    assert openpi_camera_warning("lerobot", (), "x") is None
