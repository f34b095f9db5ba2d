"""`datafarm export-openpi`: put an openpi-format dataset where openpi reads it, and say how.

openpi reads a LeRobot dataset only as `$HF_LEROBOT_HOME/<repo_id>` (LeRobot's home: the
`HF_LEROBOT_HOME` environment variable, else `$HF_HOME/lerobot`, else
`~/.cache/huggingface/lerobot`). `export_openpi` links the dataset there (or copies it), and
returns the lines of an openpi `TrainConfig` that fine-tunes pi0.5-DROID on it (openpi's own
`pi05_droid_finetune`, `src/openpi/training/config.py`, with this repo id) and the command that
computes the dataset's own normalisation statistics (openpi's `scripts/compute_norm_stats.py`;
that config reuses DROID's statistics, as openpi advises, so the command is optional).
"""

from __future__ import annotations

import os
import re
import shutil
from dataclasses import dataclass
from pathlib import Path

from datafarm.errors import DataError, InputError, OutputError
from datafarm.export.convert import camera_features
from datafarm.export.formats import OPENPI_CAMERAS
from datafarm.export.lerobot import PROVENANCE_PATH, dataset_kind, read_json_object

REPO_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*/[A-Za-z0-9][A-Za-z0-9._-]*$")
CONFIG_NAME = "pi05_droid_finetune_datafarm"


@dataclass(frozen=True)
class OpenpiExport:
    """Where the dataset now is for openpi, how it got there, and what to run."""

    target: Path
    how: str  # "linked", "copied" or "already there"
    config_lines: tuple[str, ...]
    norm_stats_command: str
    warning: str | None


def lerobot_home() -> Path:
    """LeRobot's dataset home, as LeRobot computes it (HF_LEROBOT_HOME, else $HF_HOME/lerobot)."""
    if os.environ.get("HF_LEROBOT_HOME"):
        return Path(os.environ["HF_LEROBOT_HOME"]).expanduser()
    hf_home = Path(os.environ.get("HF_HOME", "~/.cache/huggingface")).expanduser()
    return hf_home / "lerobot"


def openpi_config_lines(repo_id: str) -> tuple[str, ...]:
    """A TrainConfig for openpi's `_CONFIGS`: its pi05_droid_finetune with this repo id."""
    return (
        "TrainConfig(",
        f'    name="{CONFIG_NAME}",',
        "    model=pi0_config.Pi0Config(pi05=True, action_dim=32, action_horizon=16),",
        "    data=LeRobotDROIDDataConfig(",
        f'        repo_id="{repo_id}",',
        "        base_config=DataConfig(prompt_from_task=True),",
        "        assets=AssetsConfig(",
        '            assets_dir="gs://openpi-assets/checkpoints/pi05_droid/assets",',
        '            asset_id="droid",',
        "        ),",
        "    ),",
        '    weight_loader=weight_loaders.CheckpointWeightLoader("gs://openpi-assets/checkpoints/pi05_droid/params"),',
        "    num_train_steps=20_000,",
        "    batch_size=32,",
        "),",
    )


def _check_dataset(root: Path) -> str | None:
    """DataError unless `root` is a datafarm dataset in the openpi format; the camera warning."""
    if dataset_kind(root) != "datafarm":
        raise DataError(f"{root}: is not a dataset datafarm wrote (no {PROVENANCE_PATH})")
    info = read_json_object(root / "meta" / "info.json")
    if info.get("codebase_version") != "v2.1" or "actions" not in info.get("features", {}):
        raise DataError(
            f"{root / 'meta/info.json'}: is LeRobot {info.get('codebase_version')} with "
            f"{'openpi' if 'actions' in info.get('features', {}) else 'LeRobot'}'s names; openpi's pinned "
            f"reader needs the openpi format: datafarm convert {root} --format openpi --out DIR"
        )
    missing = [k for k in OPENPI_CAMERAS if k not in camera_features(info["features"])]
    if not missing:
        return None
    return f"warning: {root}: lacks the cameras {missing} that openpi's DROID input mapping reads"


def _place(root: Path, target: Path, copy: bool) -> str:
    """Link or copy root to target (through a temporary name); "already there" for our own link."""
    if target.is_symlink() and target.resolve() == root.resolve():
        return "already there"
    if target.exists() or target.is_symlink():
        raise OutputError(f"{target}: already exists; remove it or choose another --repo-id")
    tmp = target.with_name(f".{target.name}.tmp")
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
        if tmp.is_symlink() or tmp.is_file():
            tmp.unlink()
        shutil.rmtree(tmp, ignore_errors=True)
        if copy:
            shutil.copytree(root, tmp, symlinks=True)
        else:
            tmp.symlink_to(root.resolve(), target_is_directory=True)
        os.replace(tmp, target)
    except OSError as exc:
        raise OutputError(f"{target}: cannot place the dataset there ({exc.strerror or exc})") from None
    return "copied" if copy else "linked"


def export_openpi(dataset: str | Path, repo_id: str, *, copy: bool = False) -> OpenpiExport:
    """Place the openpi-format dataset at `dataset` as `lerobot_home() / repo_id` (a symbolic
    link, or a copy with copy=True) and say what to put in openpi's config and run."""
    root = Path(dataset)
    if not REPO_ID.match(repo_id):
        raise InputError(f"--repo-id must look like 'owner/name' (letters, digits, . _ -), got {repo_id!r}")
    warning = _check_dataset(root)
    target = lerobot_home() / repo_id
    how = _place(root, target, copy)
    command = f"uv run scripts/compute_norm_stats.py --config-name {CONFIG_NAME}"
    return OpenpiExport(target, how, openpi_config_lines(repo_id), command, warning)


__all__ = ["CONFIG_NAME", "OpenpiExport", "export_openpi", "lerobot_home", "openpi_config_lines"]
