"""Planner-agnostic alignment operators (endpoint selection, path optimisation, retiming)."""

from datafarm.align.endpoint import (
    EndpointRecord,
    endpoint_cost,
    select_endpoint,
    select_endpoint_recorded,
)
from datafarm.align.path import (
    AffinePreprocess,
    PathConfig,
    PathCost,
    optimize_path,
    path_cost,
    preprocessing_operator,
    weighted_path_cost,
)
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
    "AffinePreprocess",
    "ArcLengthPath",
    "CostModel",
    "EndpointRecord",
    "PathConfig",
    "PathCost",
    "RetimeConfig",
    "RetimeRecord",
    "RetimedStroke",
    "arc_length_path",
    "endpoint_cost",
    "optimize_path",
    "path_cost",
    "pchip_eval",
    "pchip_slopes",
    "preprocessing_operator",
    "retime",
    "retiming_objective",
    "select_endpoint",
    "select_endpoint_recorded",
    "split_strokes",
    "time_fractions",
    "time_scaling",
    "weighted_path_cost",
]
