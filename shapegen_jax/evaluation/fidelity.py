"""Observation fidelity: how close ShapeGen's composited observation is to what the
camera would really see, a number the paper could not measure on a real robot.

For a frame t of a generated episode, the ground truth is a render of the same world
with the test shape at T_j(t) (and pour_water's test mug at its pose) and the robot at
the corrected action a_t'. Both clouds are the full cropped back-projections (every
valid pixel, before downsampling, so the number measures compositing, not sampling).
The Chamfer distance is symmetric: the mean of the two one-sided mean nearest-neighbour
distances, in mm. Most pixels see the unchanged table, so the number is also given over
the foreground alone (points more than FOREGROUND_HEIGHT above the table).

Where the composite differs from the truth: the arm is moved as a rigid 2.5-D layer by
T^g_t, so its newly visible sides are missing and the arm links, which would bend
differently, are shifted instead; pixels that the source object hid and the empty
workspace depth cannot fill (the arm behind it) stay empty.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy.spatial import cKDTree

from shapegen_jax.generation.config import GenerationConfig
from shapegen_jax.generation.observation import (SourceFrames, composite_chunks,
                                                 cropped_clouds)
from shapegen_jax.geometry.raycast import ObjectRenderer

FOREGROUND_HEIGHT = 0.005  # m above the table top: what counts as foreground


def chamfer_mm(a: np.ndarray, b: np.ndarray) -> float:
    """Symmetric Chamfer distance (mm) between clouds a [N, 3] and b [M, 3] (m); nan if
    either is empty."""
    if not len(a) or not len(b):
        return float("nan")
    d_ab, _ = cKDTree(b).query(a)
    d_ba, _ = cKDTree(a).query(b)
    return 500.0 * (float(d_ab.mean()) + float(d_ba.mean()))


def _foreground(points: np.ndarray) -> np.ndarray:
    return points[points[:, 2] > FOREGROUND_HEIGHT]


class FidelityMeter:
    """Fidelity of generated episodes, a few frames each. Keeps the decoded source
    frames of the current demo only (memory: one episode)."""

    def __init__(self, setup, every: int = 25, config: GenerationConfig = GenerationConfig()):
        self.setup = setup
        self.every = max(1, int(every))
        self.config = config
        self._demo_index = None

    def _decode(self, demo_index: int):
        if self._demo_index != demo_index:
            setup = self.setup
            demo = setup.demos[demo_index]
            removed = [setup.object_name] + ([setup.anchor_name] if setup.anchor_name else [])
            self._frames = SourceFrames(demo, removed)
            self._demo_index = demo_index
        return self._frames

    def measure(self, demo_index: int, sub, plan) -> dict:
        """Measures frames 0, every, 2 every, ... of one generated episode. Returns
        per-frame Chamfer distances (mm): {shapegen, source, shapegen_foreground,
        source_foreground} -> list."""
        setup = self.setup
        demo = setup.demos[demo_index]
        world = setup.worlds[demo_index]
        frames = self._decode(demo_index)
        indices = np.arange(0, frames.length, self.every)
        camera = demo.camera
        objects = [(ObjectRenderer(mesh, camera.intrinsics, camera.width, camera.height),
                    poses) for mesh, poses in plan.objects(sub)]
        config = dataclasses.replace(self.config, chunk_frames=len(indices))
        _, _, points, keep = next(composite_chunks(frames, objects, plan.offsets, config,
                                                   frame_indices=indices))
        generated = [p[k] for p, k in zip(points, keep)]
        c2b = np.asarray(camera.T_c2b, np.float64)
        names = [sub.object_name] + ([sub.anchor.object_name] if sub.anchor else [])
        truth, source = [], []
        for t in indices:
            placed = {name: (mesh, c2b @ np.asarray(poses[t], np.float64))
                      for name, (mesh, poses) in zip(names, plan.objects(sub))}
            truth.append(world.render(placed, np.asarray(plan.actions[t], np.float64),
                                      float(demo.gripper[t])).depth)
            source.append(frames.depth(np.array([t]))[0])
        truth = cropped_clouds(np.stack(truth), demo, self.config)
        source = cropped_clouds(np.stack(source), demo, self.config)
        out = {}
        for key, clouds in (("shapegen", generated), ("source", source)):
            out[key] = [chamfer_mm(c, g) for c, g in zip(clouds, truth)]
            out[f"{key}_foreground"] = [chamfer_mm(_foreground(c), _foreground(g))
                                        for c, g in zip(clouds, truth)]
        return out


def summarize(per_episode: list[dict]) -> dict:
    """Mean and p95 (mm) over every measured frame of FidelityMeter.measure results."""
    out = {"frames": int(sum(len(e["shapegen"]) for e in per_episode))}
    for key in ("shapegen", "source", "shapegen_foreground", "source_foreground"):
        values = np.asarray([v for e in per_episode for v in e[key]], float)
        values = values[np.isfinite(values)]
        out[f"{key}_mean"] = float(values.mean()) if len(values) else float("nan")
        out[f"{key}_p95"] = float(np.percentile(values, 95)) if len(values) else float("nan")
    return out
