"""The source demos themselves as a DP3/ManiFlow zarr, processed exactly as generated
episodes are: the recorded depth back-projected, cropped to the workspace box
(observation.cropped_clouds) and sampled to N points (sampling.downsample), with the
recorded actions and widths. A policy trained on "source" and one trained on "source +
ShapeGen" then differ only in the generated episodes.

    write_source_zarr([load_demo("demos/hang_mug_0"), ...], "generated/source.zarr", config)
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

from shapegen_jax.generation import sampling
from shapegen_jax.generation.config import GenerationConfig
from shapegen_jax.generation.observation import cropped_clouds
from shapegen_jax.generation.writer import EpisodeWriter

CHUNK = 32  # frames back-projected per call


def source_points(demo, config: GenerationConfig) -> np.ndarray:
    """The demo's observations, [L, N, 3] float32 base frame (N = config.num_points)."""
    out = np.empty((demo.num_frames, config.num_points, 3), np.float32)
    for start in range(0, demo.num_frames, CHUNK):
        frames = range(start, min(start + CHUNK, demo.num_frames))
        depths = np.stack([demo.depth(t) for t in frames])
        for t, cloud in zip(frames, cropped_clouds(depths, demo, config)):
            out[t] = sampling.downsample(cloud, config.num_points, config.sampling,
                                         config.oversample, seed=config.seed + t)
    return out


def write_source_zarr(demos: Sequence, path: str | Path, config: GenerationConfig,
                      action_is_next: bool = True) -> Path:
    """Writes one episode per demo (metadata: the demo folder, "source": true)."""
    writer = EpisodeWriter(path, num_points=config.num_points, action_is_next=action_is_next,
                           table_margin=config.table_margin)
    for demo in demos:
        writer.add_episode(source_points(demo, config), demo.actions, demo.gripper,
                           {"source_demo": str(demo.root), "source": True})
    return Path(path)
