"""JSON helpers shared by every writer of JSON files (bundles, reports, alignment records)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np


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
