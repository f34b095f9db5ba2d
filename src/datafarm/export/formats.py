"""The dataset formats `datafarm generate/convert --format` names, and what openpi needs of them.

openpi   LeRobot v2.1, openpi's DROID names, PNG images inside the parquet files: what
         openpi's DROID fine-tuning (`pi05_droid_finetune`) reads through the LeRobot
         version it pins. The default while openpi pins a v2.1 reader.
lerobot  LeRobot v3.0, LeRobot's DROID names (its `port_droid` example), mp4 video,
         quantile statistics q01..q99: what current LeRobot (>= 0.5, Python >= 3.12) loads
         and trains on (ACT, pi0.5 with QUANTILES normalisation).
v21      the same as openpi (the name before there were two layouts).
v30      LeRobot v3.0 with openpi's names and PNG images (kept for datasets written so; no
         LeRobot policy finds its state or actions).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from datafarm.errors import InputError
from datafarm.export.lerobot import IMAGE_KEYS, QUANTILES, DatasetSpec
from datafarm.export.video import VideoConfig


@dataclass(frozen=True)
class Format:
    """One --format: the LeRobot version, the feature naming, video or not, quantiles or not."""

    version: str
    naming: str
    video: bool
    quantiles: bool
    openpi: bool  # the layout openpi's DROID fine-tuning reads


FORMATS: dict[str, Format] = {
    "openpi": Format("v2.1", "openpi", video=False, quantiles=False, openpi=True),
    "lerobot": Format("v3.0", "lerobot", video=True, quantiles=True, openpi=False),
    "v21": Format("v2.1", "openpi", video=False, quantiles=False, openpi=True),
    "v30": Format("v3.0", "openpi", video=False, quantiles=False, openpi=False),
}
DEFAULT_FORMAT = "openpi"
# openpi's DROID input mapping reads all three cameras (`exterior_image_2_left` included).
OPENPI_CAMERAS: tuple[str, ...] = IMAGE_KEYS


def check_format(fmt: str) -> Format:
    """The Format named `fmt` (InputError naming the choices otherwise)."""
    if fmt not in FORMATS:
        raise InputError(f"--format must be one of {sorted(FORMATS)}, got {fmt!r}")
    return FORMATS[fmt]


def spec_for(
    fmt: str,
    image_keys: Sequence[str] = (),
    *,
    cartesian: bool = True,
    source_prefix: str | None = None,
    video: VideoConfig | None = None,
) -> DatasetSpec:
    """The writer's DatasetSpec of format `fmt` (image_keys: openpi's camera names)."""
    f = check_format(fmt)
    return DatasetSpec(
        version=f.version,  # type: ignore[arg-type]
        naming=f.naming,  # type: ignore[arg-type]
        image_keys=tuple(image_keys),
        cartesian=cartesian,
        source_prefix=source_prefix,
        video=(video or VideoConfig()) if f.video and image_keys else None,
        quantiles=QUANTILES if f.quantiles else (),
    )


def openpi_camera_warning(fmt: str, image_keys: Sequence[str], what: str) -> str | None:
    """A warning line when an openpi-targeted dataset lacks cameras openpi reads, else None."""
    if not check_format(fmt).openpi:
        return None
    missing = [k for k in OPENPI_CAMERAS if k not in image_keys]
    if not missing:
        return None
    return (
        f"warning: {what}: --format {fmt} targets openpi, whose DROID input mapping reads the cameras "
        f"{list(OPENPI_CAMERAS)}; this dataset lacks {missing}, so openpi's fine-tuning will fail on it"
    )


__all__ = [
    "DEFAULT_FORMAT",
    "FORMATS",
    "OPENPI_CAMERAS",
    "Format",
    "check_format",
    "openpi_camera_warning",
    "spec_for",
]
