"""The import report's figure: a few frames with the scanned mesh rendered at the tracked
pose over the depth, the SAM2 mask's outline and the logged end effector projected, and
the per-frame check series below them."""

from __future__ import annotations

from pathlib import Path
from typing import Mapping, Sequence

import cv2
import matplotlib.pyplot as plt
import numpy as np

from shapegen_jax.geometry import transforms
from shapegen_jax.visualization.figures import save_figure

_COLOURS = ((0.95, 0.35, 0.2), (0.2, 0.6, 0.95), (0.3, 0.8, 0.3))


def report_figure(path: Path, frames, objects: Mapping, renders: Mapping[str, np.ndarray],
                  actions: np.ndarray, T_c2b: np.ndarray, checks: Sequence,
                  num_panels: int = 4) -> Path:
    """frames: the importer's frames (depth [L, H, W], intrinsics); objects: name -> the
    importer's objects (masks [L, H, W]); renders: name -> [L, H, W] rendered depth;
    actions: [L, 4, 4] resampled EE poses (base frame)."""
    L = frames.depth.shape[0]
    shown = np.unique(np.linspace(0, L - 1, num_panels).round().astype(int))
    fig = plt.figure(figsize=(3.2 * len(shown), 4.8))
    grid = fig.add_gridspec(2, len(shown), height_ratios=(2.2, 1.0))
    finite = frames.depth[frames.depth > 0]
    lo, hi = (np.percentile(finite, [2, 98]) if finite.size else (0.0, 1.0))
    tcp_c = transforms.apply_frames(transforms.invert(T_c2b)[None] @ actions,
                                    np.zeros((1, 3)))[:, 0]              # [L, 3] camera
    K = frames.intrinsics
    for column, t in enumerate(shown):
        ax = fig.add_subplot(grid[0, column])
        grey = np.clip((frames.depth[t] - lo) / max(hi - lo, 1e-6), 0, 1)
        image = np.repeat(np.where(frames.depth[t] > 0, 1.0 - 0.7 * grey, 0.0)[..., None], 3, -1)
        for k, (name, obj) in enumerate(objects.items()):
            colour = np.asarray(_COLOURS[k % len(_COLOURS)])
            hit = np.isfinite(renders[name][t])
            image[hit] = 0.5 * image[hit] + 0.5 * colour
            outline = cv2.morphologyEx(obj.masks[t].astype(np.uint8), cv2.MORPH_GRADIENT,
                                       np.ones((3, 3), np.uint8)) > 0
            image[outline] = colour * 0.6
        ax.imshow(image)
        if tcp_c[t, 2] > 0:
            u, v = (K @ tcp_c[t])[:2] / tcp_c[t, 2]
            ax.plot([u], [v], marker="+", color="yellow", markersize=12, mew=2)
        ax.set_title(f"frame {t}", fontsize=9)
        ax.set_axis_off()
    ax = fig.add_subplot(grid[1, :])
    for check in checks:
        series = check.severity()
        if series.size and np.isfinite(series).any():
            ax.plot(np.minimum(series, 3.0), label=check.name, lw=1)
    ax.axhline(1.0, color="k", lw=0.6, ls="--")
    ax.set_xlabel("frame")
    ax.set_ylabel("check / bound (> 1 fails)", fontsize=8)
    ax.set_ylim(bottom=0)
    ax.legend(fontsize=7, ncol=3, loc="upper right")
    fig.suptitle("mesh at the tracked pose (colour), mask outline, logged TCP (+)", fontsize=10)
    return save_figure(fig, path)
