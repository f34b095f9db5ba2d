"""`datafarm convert`: a datafarm dataset rewritten in another --format, without re-simulating.

The episodes are read back with the reference readers (`read_episodes`: joint and gripper
positions, cartesian pose, actions, instruction, timestamps), the camera frames from the
source's own storage (PNG inside the parquet files, or the mp4 files of the "lerobot" format),
and written by `LeRobotWriter` with the target format's spec. Vectors survive any round trip
exactly (float32 either way); frames pass through the video codec once when the target stores
video (within `datafarm.export.video.MAX_MEAN_ABS_ERROR` of the source's), and a video source's
decoded frames are what a PNG target stores.

The new dataset is written under a hidden sibling (`.<name>.convert-tmp`) and renamed to `--out`
once every episode is in: an interrupted or failed conversion leaves `--out` as it was. Its
`meta/datafarm.json` is the source's provenance with `fmt` set to the target format and
`converted_from` naming the source (path, codebase version, format, episode count).
"""

from __future__ import annotations

import io
import os
import shutil
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from PIL import Image

from datafarm.errors import DataError, InputError, OutputError
from datafarm.export.formats import check_format, openpi_camera_warning, spec_for
from datafarm.export.lerobot import (
    IMAGE_KEYS,
    LEROBOT_IMAGE_FEATURES,
    PROVENANCE_PATH,
    V30_EPISODES_PATH,
    LeRobotWriter,
    check_dataset_root,
    dataset_kind,
    read_json_object,
)
from datafarm.export.video import decode_mp4
from datafarm.reference.readers import read_episodes


@dataclass(frozen=True)
class ConvertSummary:
    """What `convert` wrote. warning: the openpi camera warning, or None."""

    root: Path
    fmt: str
    episodes: int
    frames: int
    cameras: tuple[str, ...]
    warning: str | None

    def line(self) -> str:
        return f"wrote {self.episodes} episodes ({self.frames} frames) as --format {self.fmt} to {self.root}"


def camera_features(features: Mapping[str, Mapping[str, Any]]) -> dict[str, str]:
    """openpi camera name -> feature name, for the cameras a dataset's info.json declares."""
    out = {}
    for key in IMAGE_KEYS:
        for name in (key, LEROBOT_IMAGE_FEATURES[key]):
            if name in features and features[name]["dtype"] in ("image", "video"):
                out[key] = name
    return out


def _png_column(table: Any, name: str, where: str) -> np.ndarray:
    """A parquet image column (Hugging Face image structs of PNG bytes) -> (T, H, W, 3) uint8."""
    try:
        frames = [
            np.asarray(Image.open(io.BytesIO(v["bytes"])).convert("RGB"))
            for v in table.column(name).to_pylist()
        ]
    except (OSError, TypeError, KeyError) as exc:
        raise DataError(f"{where}: field {name!r} holds no PNG images ({exc})") from None
    return np.stack(frames)


def _episode_rows(root: Path, info: Mapping[str, Any]) -> list[dict[str, Any]]:
    """v3.0: the meta/episodes rows in episode order (v2.1: one row per episode index)."""
    if info["codebase_version"] != "v3.0":
        return [{"episode_index": i} for i in range(int(info["total_episodes"]))]
    rows = []
    for path in sorted(
        root.glob(V30_EPISODES_PATH.replace("{chunk_index:03d}", "*").replace("{file_index:03d}", "*"))
    ):
        rows += pq.read_table(path).to_pylist()
    rows = sorted(
        (r for r in rows if r["episode_index"] < info["total_episodes"]), key=lambda r: r["episode_index"]
    )
    return rows


def episode_images(
    root: Path, info: Mapping[str, Any], row: Mapping[str, Any], cameras: Mapping[str, str]
) -> dict[str, np.ndarray]:
    """The frames of one episode of a datafarm dataset: openpi camera name -> (T, H, W, 3) uint8."""
    index = int(row["episode_index"])
    where = f"{root}: episode {index}"
    feats = info["features"]
    out: dict[str, np.ndarray] = {}
    in_parquet = [name for name in cameras.values() if feats[name]["dtype"] == "image"]
    table = None
    if in_parquet:
        if info["codebase_version"] == "v3.0":
            path = root / info["data_path"].format(
                chunk_index=row["data/chunk_index"], file_index=row["data/file_index"]
            )
            table = pq.read_table(path, columns=[*in_parquet, "episode_index"])
            table = table.filter(pa.array(table.column("episode_index").to_numpy() == index))
        else:
            chunk = index // int(info["chunks_size"])
            path = root / info["data_path"].format(episode_chunk=chunk, episode_index=index)
            table = pq.read_table(path, columns=in_parquet)
    for key, name in cameras.items():
        if feats[name]["dtype"] == "image":
            out[key] = _png_column(table, name, f"{where}")
            continue
        video = info["video_path"].format(
            video_key=name,
            chunk_index=row[f"videos/{name}/chunk_index"],
            file_index=row[f"videos/{name}/file_index"],
        )
        frames = decode_mp4(str(root / video), f"{root / video}")
        start = round(float(row[f"videos/{name}/from_timestamp"]) * float(info["fps"]))
        out[key] = frames[start : start + int(row["length"])]
    return out


def _check_source(src: Path, out: Path) -> tuple[dict[str, Any], dict[str, Any]]:
    if dataset_kind(src) != "datafarm":
        raise DataError(f"{src}: is not a dataset datafarm wrote (no {PROVENANCE_PATH})")
    if src.resolve() == out.resolve():
        raise InputError(f"--out {out}: is the source dataset; choose another folder")
    return read_json_object(src / "meta" / "info.json"), read_json_object(src / PROVENANCE_PATH)


def convert(
    src: str | Path,
    fmt: str,
    out: str | Path,
    *,
    overwrite: bool = False,
    progress: Callable[[int, int], None] | None = None,
) -> ConvertSummary:
    """Rewrite the datafarm dataset at `src` as --format `fmt` at `out` (see the module docstring).

    progress: called with (episodes written, total) after each episode.
    """
    src, out = Path(src), Path(out)
    check_format(fmt)
    info, provenance = _check_source(src, out)
    check_dataset_root(out, overwrite)
    cameras = camera_features(info["features"])
    cartesian = any(
        k in info["features"] for k in ("cartesian_position", "observation.state.cartesian_position")
    )
    spec = spec_for(
        fmt, tuple(cameras), cartesian=cartesian, source_prefix=provenance.get("source", "datafarm")
    )
    rows = _episode_rows(src, info)
    record = {k: v for k, v in provenance.items() if k not in ("source", "feature_meanings")}
    source = {"path": str(src), "codebase_version": info["codebase_version"], "fmt": provenance.get("fmt")}
    record |= {"fmt": fmt, "converted_from": source | {"episodes": len(rows)}}
    tmp = out.with_name(f".{out.name}.convert-tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    try:
        frames = _write_all(src, info, rows, cameras, LeRobotWriter(tmp, spec, provenance=record), progress)
        _replace(tmp, out)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    warning = openpi_camera_warning(fmt, tuple(cameras), str(out))
    return ConvertSummary(out, fmt, len(rows), frames, tuple(cameras), warning)


def _write_all(
    src: Path,
    info: Mapping[str, Any],
    rows: list[dict[str, Any]],
    cameras: Mapping[str, str],
    writer: LeRobotWriter,
    progress: Callable[[int, int], None] | None,
) -> int:
    episodes = read_episodes(src, max_episodes=len(rows))
    for done, (row, ep) in enumerate(zip(rows, episodes, strict=True), start=1):
        writer.add_episode(ep, episode_images(src, info, row | {"length": ep.num_frames}, cameras))
        if progress is not None:
            progress(done, len(rows))
    return writer.total_frames


def _replace(tmp: Path, out: Path) -> None:
    """Move the finished dataset into place (a datafarm dataset there is replaced)."""
    try:
        if out.is_dir():  # a datafarm dataset, an empty folder or an interrupted write's leftovers
            shutil.rmtree(out)
        os.replace(tmp, out)
    except OSError as exc:
        raise OutputError(
            f"{out}: cannot move the converted dataset into place ({exc.strerror or exc})"
        ) from None


__all__ = ["ConvertSummary", "camera_features", "convert", "episode_images"]
