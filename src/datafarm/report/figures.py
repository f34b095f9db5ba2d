"""The alignment report's figures: matplotlib on the Agg canvas, no pyplot state.

Every function draws numbers it is given (computed and stored in metrics.json by
`datafarm.report.build`) and writes one PNG; none computes a figure of its own.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # before anything draws: no display is ever needed

# isort: split
import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure
from matplotlib.ticker import NullFormatter, ScalarFormatter
from scipy.stats import gaussian_kde

REFERENCE_COLOR = "black"
_CYCLE = (
    "tab:orange",
    "tab:blue",
    "tab:green",
    "tab:red",
    "tab:purple",
    "tab:brown",
    "tab:pink",
    "tab:olive",
)
GRID = 100  # density grid points per axis
DPI = 110


def source_colors(names: Sequence[str], reference: str) -> dict[str, str]:
    """A fixed colour per source: black for the reference, then a qualitative cycle in order."""
    others = [n for n in names if n != reference]
    colors = {n: _CYCLE[i % len(_CYCLE)] for i, n in enumerate(others)}
    colors[reference] = REFERENCE_COLOR
    return colors


@dataclass(frozen=True)
class DensityPanel:
    """One source in a projection figure: its 2-D points (N, 2) (a subsample is drawn), its own
    KDE with its outer level (None when its points span no area), and its inside share."""

    points: np.ndarray
    kde: gaussian_kde | None
    level: float | None
    inside: float


def _grid(panels: Mapping[str, DensityPanel]) -> tuple[np.ndarray, np.ndarray]:
    """Mesh (GRID, GRID) x2 covering the 0.5-99.5 % range of all points, with a 15 % margin."""
    pts = np.concatenate([p.points for p in panels.values()])
    lo, hi = np.percentile(pts, 0.5, axis=0), np.percentile(pts, 99.5, axis=0)
    pad = 0.15 * np.maximum(hi - lo, 1e-9)
    xs = np.linspace(lo[0] - pad[0], hi[0] + pad[0], GRID)
    ys = np.linspace(lo[1] - pad[1], hi[1] + pad[1], GRID)
    return np.meshgrid(xs, ys)


def _contour(
    ax: Axes, kde: gaussian_kde, level: float, X: np.ndarray, Y: np.ndarray, color: str, width: float
) -> None:
    """The level set {p = level} of kde on the mesh (X, Y), where the mesh crosses it."""
    Z = kde(np.stack([X.ravel(), Y.ravel()])).reshape(X.shape)
    if Z.max() > level > Z.min():
        ax.contour(X, Y, Z, levels=[level], colors=[color], linewidths=width)


def density_figure(
    path: Path,
    title: str,
    panels: Mapping[str, DensityPanel],
    reference: str,
    explained: Sequence[float] | np.ndarray,
    max_points: int = 1500,
) -> Path:
    """PCA scatter + KDE contours: every source's outer contour (thin, its colour) and the
    reference's outer contour (thick black); the legend gives each source's inside share."""
    colors = source_colors(list(panels), reference)
    X, Y = _grid(panels)
    fig = Figure(figsize=(6.4, 5.2), dpi=DPI)
    ax = fig.add_subplot()
    rng = np.random.default_rng(0)  # which points are drawn only; no number depends on it
    for name, p in panels.items():
        idx = rng.permutation(len(p.points))[:max_points]
        label = f"{name}: {100 * p.inside:.0f} % inside"
        x, y = p.points[idx, 0], p.points[idx, 1]
        ax.scatter(x, y, s=3, alpha=0.25, color=colors[name], label=label, rasterized=True)
        if p.kde is not None and p.level is not None:
            width = 2.4 if name == reference else 1.2
            _contour(ax, p.kde, p.level, X, Y, colors[name], width)
    ax.set_xlim(X[0, 0], X[0, -1])
    ax.set_ylim(Y[0, 0], Y[-1, 0])
    ax.set_xlabel(f"PC 1 ({100 * explained[0]:.0f} % of the reference's variance)")
    ax.set_ylabel(f"PC 2 ({100 * explained[1]:.0f} %)")
    ax.set_title(title, fontsize=10)
    ax.legend(loc="best", fontsize=8, markerscale=4, framealpha=0.8)
    fig.tight_layout()
    fig.savefig(path)
    return path


def _step_histograms(
    ax: Axes, edges: np.ndarray, counts: Mapping[str, Sequence[int]], colors: Mapping[str, str]
) -> None:
    """Each source's histogram as a share of its own samples (step lines)."""
    for name, c in counts.items():
        c_arr = np.asarray(c, dtype=np.float64)
        if c_arr.sum() > 0:
            ax.stairs(c_arr / c_arr.sum(), edges, color=colors[name], label=name, linewidth=1.4)


def _set_scale(ax: Axes, scale: str) -> None:
    """x axis "linear", "log" (plain-number ticks) or "symlog" (linear within +-1)."""
    if scale == "log":
        ax.set_xscale("log")
        ax.xaxis.set_major_formatter(ScalarFormatter())
        ax.xaxis.set_minor_formatter(NullFormatter())
    elif scale == "symlog":
        ax.set_xscale("symlog", linthresh=1.0)


def histogram_figure(
    path: Path,
    title: str,
    xlabel: str,
    edges: np.ndarray,
    counts: Mapping[str, Sequence[int]],
    reference: str,
    lines: Mapping[str, float] | None = None,
    scale: str = "linear",
) -> Path:
    """Step histograms per source (share of its samples per bin) with labelled vertical lines."""
    colors = source_colors(list(counts), reference)
    fig = Figure(figsize=(6.4, 4.0), dpi=DPI)
    ax = fig.add_subplot()
    _step_histograms(ax, edges, counts, colors)
    for i, (label, x) in enumerate((lines or {}).items()):
        ax.axvline(
            x, color="0.4", linestyle=("--", ":", "-.")[i % 3], linewidth=1.0, label=f"{label} = {x:.3g}"
        )
    _set_scale(ax, scale)
    ax.set_xlabel(xlabel)
    ax.set_ylabel("share of samples")
    ax.set_title(title, fontsize=10)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    return path


def speed_figure(
    path: Path,
    profiles: Mapping[str, Mapping[str, Sequence[float]]],
    boundary_edges: np.ndarray,
    boundary_counts: Mapping[str, Sequence[int]],
    reference: str,
    v_grip: float,
) -> Path:
    """Left: each source's median stroke speed profile over normalised time with its
    25-75 % band. Right: boundary-speed histograms with v_grip."""
    colors = source_colors(list(profiles), reference)
    fig = Figure(figsize=(10.0, 4.0), dpi=DPI)
    ax_p, ax_b = fig.subplots(1, 2)
    for name, prof in profiles.items():
        med = np.asarray(prof["median"])
        if len(med) == 0:
            continue
        u = np.linspace(0.0, 1.0, len(med))
        ax_p.plot(u, med, color=colors[name], label=name)
        ax_p.fill_between(u, prof["q25"], prof["q75"], color=colors[name], alpha=0.15, linewidth=0)
    ax_p.set_xlabel("normalised stroke time")
    ax_p.set_ylabel("joint speed ||dq/dt|| (rad/s)")
    ax_p.set_title("stroke speed profiles (median, 25-75 %)", fontsize=10)
    ax_p.legend(fontsize=8)
    _step_histograms(ax_b, boundary_edges, boundary_counts, colors)
    ax_b.axvline(v_grip, color="0.4", linestyle="--", label=f"v_grip = {v_grip:.3g} rad/s")
    ax_b.set_xlabel("joint speed at gripper events (rad/s)")
    ax_b.set_ylabel("share of event frames")
    ax_b.set_title("boundary speeds", fontsize=10)
    ax_b.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    return path


def descriptor_figure(
    path: Path,
    panels: Mapping[str, tuple[np.ndarray, Mapping[str, Sequence[int]]]],
    reference: str,
    columns: int = 3,
) -> Path:
    """A grid of step histograms, one panel per descriptor: {name: (edges, counts per source)}."""
    names = list(panels)
    rows = -(-len(names) // columns)
    fig = Figure(figsize=(3.6 * columns, 2.8 * rows), dpi=DPI)
    axes = np.atleast_1d(fig.subplots(rows, columns)).reshape(-1)
    for ax, name in zip(axes, names, strict=False):
        edges, counts = panels[name]
        _step_histograms(ax, edges, counts, source_colors(list(counts), reference))
        ax.set_title(name, fontsize=9)
        ax.tick_params(labelsize=7)
    for ax in axes[len(names) :]:
        ax.set_visible(False)
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path)
    return path


__all__ = [
    "REFERENCE_COLOR",
    "DensityPanel",
    "density_figure",
    "descriptor_figure",
    "histogram_figure",
    "source_colors",
    "speed_figure",
]
