"""The correspondence benchmark's figure: keypoints of S_a and where each method sends
them on S_j, and the real kettles' part transfer."""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

from shapegen_jax.correspondence.metrics import point_errors
from shapegen_jax.visualization.figures import plt, save_figure, set_equal_axes

_GREY = (0.72, 0.72, 0.72)


def _scatter_panel(ax, surface: np.ndarray, points: np.ndarray | None, colors, title: str,
                   view=(20, -60), marker_size: float = 55.0, surface_colors=None) -> None:
    ax.view_init(*view)
    ax.scatter(surface[:, 0], surface[:, 1], surface[:, 2],
               c=[_GREY] if surface_colors is None else surface_colors, s=1.5,
               alpha=0.5 if surface_colors is None else 0.8, depthshade=False, linewidths=0)
    if points is not None:
        ax.scatter(points[:, 0], points[:, 1], points[:, 2], c=colors, s=marker_size,
                   depthshade=False, edgecolors="black", linewidths=0.5)
    set_equal_axes(ax, surface)
    ax.set_title(title, fontsize=8)


def _legend_panel(ax, names: Sequence[str], colors) -> None:
    handles = [plt.Line2D([], [], marker="o", linestyle="", markersize=6, color=c,
                          markeredgecolor="black", markeredgewidth=0.5) for c in colors]
    ax.legend(handles, names, loc="center left", fontsize=6, frameon=False)
    ax.set_axis_off()


def keypoint_figure(rows: Sequence[dict], kettle: dict | None, num_points: int, path: Path,
                    seed: int = 0) -> Path:
    """The paper's Fig. "Qualitative comparison with feature-matching method" for every
    method: per category one row, S_a with its keypoints, S_j with the GT keypoints,
    then each method's keypoints on S_j (one colour per keypoint; S_j's surface samples
    in light grey). With `kettle`, a last row colours the first real kettle's points,
    mapped by each method onto the second, by their true part."""
    methods = list(rows[0]["predicted"]) if rows else list(kettle["methods"])
    num_cols = 3 + len(methods)  # source, GT, methods, legend
    num_rows = len(rows) + (kettle is not None)
    fig = plt.figure(figsize=(2.5 * num_cols, 2.7 * num_rows))
    cmap = plt.get_cmap("tab20")
    for i, row in enumerate(rows):
        colors = [cmap(k % 20) for k in range(len(row["names"]))]
        surface_a, surface_b = (
            shape.record.normalization.to_metric(shape.surface_samples(num_points, seed)[0])
            for shape in (row["source"], row["target"]))
        base = i * num_cols
        _scatter_panel(fig.add_subplot(num_rows, num_cols, base + 1, projection="3d"),
                       surface_a, row["keypoints_a"], colors,
                       f"{row['category']}: source {row['source'].name[:18]}")
        _scatter_panel(fig.add_subplot(num_rows, num_cols, base + 2, projection="3d"),
                       surface_b, row["truth"], colors, f"GT on {row['target'].name[:18]}")
        for k, name in enumerate(methods):
            err = 1000.0 * point_errors(row["predicted"][name], row["truth"]).mean()
            _scatter_panel(fig.add_subplot(num_rows, num_cols, base + 3 + k, projection="3d"),
                           surface_b, row["predicted"][name], colors,
                           f"{name} ({err:.1f} mm)")
        _legend_panel(fig.add_subplot(num_rows, num_cols, base + num_cols), row["names"],
                      colors)
    if kettle is not None:
        part_colors = np.array([(0.55, 0.55, 0.6), (0.85, 0.3, 0.2), (0.2, 0.6, 0.3),
                                (0.2, 0.4, 0.85)] + [cmap(k)[:3] for k in range(4, 20)])
        points, truth = kettle["figure"]["_truth"]
        base = len(rows) * num_cols
        shape_a, shape_b = kettle["shapes"]
        _scatter_panel(fig.add_subplot(num_rows, num_cols, base + 1, projection="3d"),
                       points, None, None, f"{shape_a.name}: parts",
                       surface_colors=part_colors[truth])
        surface_b = shape_b.record.normalization.to_metric(
            shape_b.surface_samples(num_points, seed)[0])
        labels_b = shape_b.part_labels(surface_b)
        _scatter_panel(fig.add_subplot(num_rows, num_cols, base + 2, projection="3d"),
                       surface_b, None, None, f"{shape_b.name}: parts",
                       surface_colors=part_colors[labels_b])
        for k, name in enumerate(methods):
            predicted, _ = kettle["figure"][name]
            acc = kettle["methods"][name]["directions"]
            acc = next(iter(acc.values()))["balanced_acc"]
            _scatter_panel(fig.add_subplot(num_rows, num_cols, base + 3 + k, projection="3d"),
                           predicted, None, None, f"{name} ({100 * acc:.0f}% bal.)",
                           surface_colors=part_colors[truth])
        part_names = kettle["library"]["part_names"]
        _legend_panel(fig.add_subplot(num_rows, num_cols, base + num_cols), part_names,
                      [tuple(c) for c in part_colors[:len(part_names)]])
    return save_figure(fig, Path(path))
