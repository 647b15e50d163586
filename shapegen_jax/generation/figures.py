"""The paper's Fig. "Visualization of generated data": point clouds of generated episodes
beside the source's, as a PNG grid (rows: source, then episodes; columns: frames) and an
animated GIF of the same rows over time."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from PIL import Image
import zarr

from shapegen_jax.generation import sampling
from shapegen_jax.generation.config import GenerationConfig
from shapegen_jax.generation.observation import cropped_clouds
from shapegen_jax.visualization.figures import plt, save_figure, set_equal_axes

MAX_ROWS = 4  # source + this many minus one generated episodes
COLUMNS = 5


def _draw(ax, points: np.ndarray, lo: np.ndarray, hi: np.ndarray, title: str = "") -> None:
    # Colour by height: the object and the gripper stand out from the table.
    ax.scatter(points[:, 0], points[:, 1], points[:, 2], c=points[:, 2], s=0.3,
               cmap="viridis", vmin=lo[2], vmax=hi[2], linewidths=0)
    set_equal_axes(ax, np.stack([lo, hi]))  # one box for every panel: clouds compare
    ax.view_init(elev=25, azim=200)
    if title:
        ax.set_title(title, fontsize=7)


def source_clouds(demo, frames, config: GenerationConfig) -> np.ndarray:
    """The source episode's own observations (no substitution, same crop and sampling):
    [len(frames), N, 3]."""
    depth = np.stack([demo.depth(t) for t in frames])
    return np.stack([sampling.downsample(cloud, config.num_points, config.sampling,
                                         config.oversample)
                     for cloud in cropped_clouds(depth, demo, config)])


def episode_figure(demo, zarr_path: Path, first_episode: int, out_dir: Path,
                   config: GenerationConfig) -> str:
    """Writes generated.png and generated.gif to out_dir; returns the PNG's name."""
    root = zarr.open(str(zarr_path), mode="r")
    ends = root["meta/episode_ends"][:]
    starts = np.concatenate([[0], ends[:-1]])
    episodes = list(range(first_episode, len(ends)))[:MAX_ROWS - 1]
    if not episodes:
        return ""
    meta = root.attrs["episodes"]
    length = int(min(ends[e] - starts[e] for e in episodes))
    columns = np.linspace(0, length - 1, COLUMNS).round().astype(int)
    source = source_clouds(demo, columns, config)
    rows = [("source", source)]
    for e in episodes:
        clouds = root["data/point_cloud"][int(starts[e]) + columns]
        rows.append((f"{meta[e]['shape']} x{meta[e]['scale']:g}", clouds))
    stacked = np.concatenate([r[1].reshape(-1, 3) for r in rows])
    lo, hi = np.percentile(stacked, 1, axis=0), np.percentile(stacked, 99, axis=0)

    fig = plt.figure(figsize=(2.2 * COLUMNS, 2.2 * len(rows)))
    for r, (name, clouds) in enumerate(rows):
        for c, t in enumerate(columns):
            ax = fig.add_subplot(len(rows), COLUMNS, r * COLUMNS + c + 1, projection="3d")
            _draw(ax, clouds[c], lo, hi, f"{name}, t={t}" if c == 0 else f"t={t}")
    png = save_figure(fig, out_dir / "generated.png")
    _gif(rows, columns, lo, hi, out_dir / "generated.gif")
    return png.name


def _gif(rows, columns, lo, hi, path: Path) -> None:
    """One GIF frame per figure column, the rows side by side."""
    images = []
    for c in range(len(columns)):
        fig = plt.figure(figsize=(2.2 * len(rows), 2.4))
        for r, (name, clouds) in enumerate(rows):
            ax = fig.add_subplot(1, len(rows), r + 1, projection="3d")
            _draw(ax, clouds[c], lo, hi, name)
        fig.canvas.draw()
        images.append(Image.fromarray(np.asarray(fig.canvas.buffer_rgba())[..., :3]))
        plt.close(fig)
    images[0].save(path, save_all=True, append_images=images[1:], duration=400, loop=0)
