"""Planner-agnostic alignment operators (endpoint selection, path optimisation, retiming)."""

from datafarm.align.retime import (
    ArcLengthPath,
    CostModel,
    RetimeConfig,
    RetimedStroke,
    RetimeRecord,
    arc_length_path,
    pchip_eval,
    pchip_slopes,
    retime,
    retiming_objective,
    split_strokes,
    time_fractions,
    time_scaling,
)

__all__ = [
    "ArcLengthPath",
    "CostModel",
    "RetimeConfig",
    "RetimeRecord",
    "RetimedStroke",
    "arc_length_path",
    "pchip_eval",
    "pchip_slopes",
    "retime",
    "retiming_objective",
    "split_strokes",
    "time_fractions",
    "time_scaling",
]
