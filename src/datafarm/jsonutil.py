"""JSON helpers shared by every writer of JSON files (bundles, reports, alignment records)."""

from __future__ import annotations

import json
import math
import os
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from datafarm.errors import OutputError


def json_safe(value: Any) -> Any:
    """value with numpy scalars / arrays turned into Python ones and non-finite floats into None
    (JSON has no NaN or infinity), recursively through dicts (keys become strings), lists, tuples."""
    if isinstance(value, dict):
        return {str(k): json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_safe(v) for v in value]
    if isinstance(value, np.ndarray):
        return json_safe(value.tolist())
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def write_json_atomic(path: Path, value: Any) -> Path:
    """Write `value` (through `json_safe`) as indented JSON to `path` via a temporary file in the
    same folder and a rename, so the file is never left half-written. OutputError when the
    folder cannot be written."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp.write_text(json.dumps(json_safe(value), indent=2) + "\n")
        os.replace(tmp, path)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise OutputError(f"{path}: cannot write ({exc.strerror})") from None
    return path


def check_output_file(path: Path) -> Path:
    """OutputError unless a file can be written at `path` (checked before any work starts): it
    must not be a folder, and its folder must exist or be creatable and be writable."""
    path = Path(path)
    if path.is_dir():
        raise OutputError(f"{path}: is a folder, expected a file name")
    parent = path.parent
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir() or not _can_write_in(parent):
        raise OutputError(f"{path}: cannot write there ({parent} is not a writable folder)")
    return path


def _can_write_in(folder: Path) -> bool:
    """Whether a probe folder can be created (and is removed at once) in `folder`: a real
    write, since permission bits do not tell for root or a read-only mount."""
    try:
        os.rmdir(tempfile.mkdtemp(prefix=".datafarm-probe-", dir=folder))
    except OSError:
        return False
    return True


def check_output_dir(path: Path) -> Path:
    """OutputError unless a folder can be written at `path` (checked before any work starts): it
    must not be a file, and it or its nearest existing parent must be a writable folder."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise OutputError(f"{path}: is a file, expected a folder")
    parent = path
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir():
        raise OutputError(f"{path}: cannot be created ({parent} is a file, not a folder)")
    if not _can_write_in(parent):
        raise OutputError(f"{path}: cannot write there ({parent} is not a writable folder)")
    return path
