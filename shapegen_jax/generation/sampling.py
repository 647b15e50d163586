"""Downsampling a composited point cloud to N points, and how well a sample covers it.

FPS is the costly step of generation on a CPU. The methods (chosen by measurement; see
`experiments/bench_generate.py`, which reports time and coverage of each):

  "fps":       exact farthest-point sampling of all points (fpsample's bucket QuickFPS).
  "voxel_fps": a voxel grid first keeps one point per cell, with the cell size chosen so
               that about `oversample` x N cells are occupied; exact FPS then picks N of
               those. The grid removes only points closer than a cell to a kept one, so
               the coverage stays within a fraction of a cell of exact FPS at a fraction
               of its cost.
  "random":    uniform random subset (the cheap baseline; poor worst-case coverage).

Fewer input points than N are padded by repeating points (DP3 expects exactly N).
"""

from __future__ import annotations

from concurrent.futures import Future, ProcessPoolExecutor
import multiprocessing

import fpsample
import numpy as np
from scipy.spatial import cKDTree

METHODS = ("fps", "voxel_fps", "random")


def _pad(points: np.ndarray, count: int, rng: np.random.Generator) -> np.ndarray:
    if len(points) == 0:
        return np.zeros((count, 3), np.float32)
    extra = rng.integers(0, len(points), count - len(points))
    return np.concatenate([points, points[extra]], 0)


def _fps(points: np.ndarray, count: int, rng: np.random.Generator) -> np.ndarray:
    # kd-tree height: measured for N = 8192, 7 is fastest on 30k-200k inputs, 5 on the
    # ~12-16k voxel candidates (26 vs 35 ms; 3 takes 58 ms).
    height = 5 if len(points) < 3 * count else 7
    height = min(height, int(np.log2(len(points))))  # the kd-line needs 2^h <= points
    start = int(rng.integers(0, len(points)))
    return points[fpsample.bucket_fps_kdline_sampling(points, count, h=height,
                                                      start_idx=start)]


def _first_per_cell(keys: np.ndarray, num_cells: int) -> np.ndarray:
    """Index of one point per occupied cell, in O(M + cells) (np.unique sorts: 3x slower).
    keys: [M] cell ids in [0, num_cells). Returns [K] point indices, in cell order."""
    owner = np.full(num_cells, -1, np.int64)
    owner[keys] = np.arange(len(keys))  # repeated cells: one of their points wins
    return owner[owner >= 0]


def voxel_subsample(points: np.ndarray, target: int, iterations: int = 6) -> np.ndarray:
    """About `target` points, one per occupied voxel (the first one in it), with
    the cell size searched geometrically from the bounding box. points: [M, 3] -> [K, 3]
    with K >= target whenever M >= target."""
    lo = points.min(0)
    extent = np.maximum(points.max(0) - lo, 1e-6)
    # Surfaces, not volumes: occupied cells grow ~ 1 / size^2.
    size = float(np.sqrt(np.sum(extent[:2] * extent[1:]) / target))
    best = points
    for _ in range(iterations):
        cells = np.floor((points - lo) / size).astype(np.int64)
        dims = cells.max(0) + 1
        keys = (cells[:, 0] * dims[1] + cells[:, 1]) * dims[2] + cells[:, 2]  # exact, no hash
        first = (_first_per_cell(keys, int(np.prod(dims))) if np.prod(dims) <= 50 * len(keys)
                 else np.unique(keys, return_index=True)[1])
        if len(first) >= target:
            best = points[first]
            if len(first) <= 1.3 * target:
                break
            size *= np.sqrt(len(first) / (1.15 * target))
        else:
            size *= np.sqrt(len(first) / (1.15 * target))
    return best


def downsample(points: np.ndarray, count: int, method: str = "voxel_fps",
               oversample: float = 1.25, seed: int = 0) -> np.ndarray:
    """points: [M, 3] float32 -> [count, 3] float32."""
    rng = np.random.default_rng(seed)
    points = np.ascontiguousarray(points, np.float32)
    if len(points) <= count:
        return _pad(points, count, rng)
    if method == "random":
        return points[rng.choice(len(points), count, replace=False)]
    if method == "voxel_fps":
        candidates = voxel_subsample(points, int(oversample * count))
        if len(candidates) <= count:
            return _pad(candidates, count, rng)
        return _fps(np.ascontiguousarray(candidates), count, rng)
    if method == "fps":
        return _fps(points, count, rng)
    raise ValueError(f"unknown downsampling method '{method}'; one of {', '.join(METHODS)}")


def coverage(points: np.ndarray, sample: np.ndarray) -> dict[str, float]:
    """How far the full cloud lies from the sample: mean, 99th percentile and max of the
    distance from every point of `points` [M, 3] to its nearest sample point [N, 3], in
    millimetres (FPS minimises the max)."""
    distance, _ = cKDTree(sample).query(points)
    return {"mean_mm": float(distance.mean() * 1e3),
            "p99_mm": float(np.percentile(distance, 99) * 1e3),
            "max_mm": float(distance.max() * 1e3)}


def _downsample_job(args) -> np.ndarray:
    return downsample(*args)


class SamplerPool:
    """Downsampling in worker processes, so FPS (single-threaded, and it holds the GIL)
    runs on every core while the main process ray-casts and composites the next chunk.

        pool = SamplerPool(workers=2)
        future = pool.submit(points, count, method, oversample, seed)   # .result() -> [N, 3]

    workers=0 runs in-process (a completed future). Workers are spawned (not forked: the
    parent runs JAX threads) and import only this module's dependencies and the main
    script's top level.
    """

    def __init__(self, workers: int = 0):
        self.workers = int(workers)
        self._executor = None
        if self.workers > 0:
            self._executor = ProcessPoolExecutor(
                self.workers, mp_context=multiprocessing.get_context("spawn"))

    def submit(self, points: np.ndarray, count: int, method: str, oversample: float,
               seed: int):
        if self._executor is None:
            future = Future()
            future.set_result(downsample(points, count, method, oversample, seed))
            return future
        return self._executor.submit(_downsample_job, (np.ascontiguousarray(points, np.float32),
                                                       count, method, oversample, seed))

    def close(self) -> None:
        if self._executor is not None:
            self._executor.shutdown(wait=True)
            self._executor = None
