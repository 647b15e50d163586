"""Novel observations (paper Sec. III-C "Novel Observation Generation"), in depth-image
space:

  1. the source object's pixels are removed by its mask and filled from the
     empty-workspace depth;
  2. the arm (foreground = depth differs from the empty depth, minus every object mask)
     is back-projected, translated by T^g_t and splatted back with a z-buffer;
  3. S_j is ray-cast at T_j(t) (open3d, host side: `ObjectRenderer`);
  4. the three layers are composited by a per-pixel depth minimum, so occlusions between
     arm, object and scene come out right;
  5. the composite is back-projected, moved to the robot base frame and cropped to the
     workspace box; `sampling.downsample` then picks N points.

Steps 1, 2, 4 and 5 are one jitted jnp function (`composite_frames`), vmapped over a
chunk of frames; `composite_chunks` feeds it a demo's frames (`SourceFrames`, decoded
once) chunk by chunk and `observe_episode` downsamples every frame. Depths are metres;
"no reading" is 0 in files and +inf inside.
"""

from __future__ import annotations

import time
from typing import Iterator, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from shapegen_jax.errors import GenerationError
from shapegen_jax.generation import sampling
from shapegen_jax.generation.config import GenerationConfig
from shapegen_jax.geometry import se3
from shapegen_jax.geometry.raycast import ObjectRenderer


def _composite_one(depth, empty, remove_mask, keep_mask, object_depth, offset, intrinsics,
                   camera_to_base, box_min, box_max, foreground_threshold):
    height, width = depth.shape
    fx, fy, cx, cy = intrinsics[0, 0], intrinsics[1, 1], intrinsics[0, 2], intrinsics[1, 2]
    inf = jnp.asarray(jnp.inf, depth.dtype)
    valid = depth > 0
    empty_valid = empty > 0
    foreground = valid & (~empty_valid | (jnp.abs(depth - empty) > foreground_threshold))
    arm = foreground & ~remove_mask & ~keep_mask

    # 1. Scene without the source object and without the arm (the arm is re-added
    #    after its move); holes take the empty workspace.
    scene = jnp.where(remove_mask | arm, empty, depth)
    scene = jnp.where(scene > 0, scene, inf)

    # 2. The arm, moved by T^g_t and splatted with a scatter-min (the z-buffer).
    v, u = jnp.meshgrid(jnp.arange(height), jnp.arange(width), indexing="ij")
    x = (u - cx) / fx * depth
    y = (v - cy) / fy * depth
    moved = jnp.stack([x, y, depth], -1) + offset  # [H, W, 3]
    z = moved[..., 2]
    safe_z = jnp.where(z > 1e-6, z, 1.0)
    u_new = jnp.round(moved[..., 0] / safe_z * fx + cx).astype(jnp.int32)
    v_new = jnp.round(moved[..., 1] / safe_z * fy + cy).astype(jnp.int32)
    inside = arm & (z > 1e-6) & (u_new >= 0) & (u_new < width) & (v_new >= 0) & (v_new < height)
    target = jnp.where(inside, v_new * width + u_new, height * width)  # overflow slot
    arm_depth = jnp.full(height * width + 1, inf, depth.dtype).at[target.ravel()].min(
        jnp.where(inside, z, inf).ravel())[:-1].reshape(height, width)

    # 3 + 4. Composite: nearest surface wins.
    composite = jnp.minimum(jnp.minimum(scene, arm_depth), object_depth)

    # 5. Back-project, to the base frame, crop.
    finite = jnp.isfinite(composite)
    zc = jnp.where(finite, composite, 0.0)
    camera_points = jnp.stack([(u - cx) / fx * zc, (v - cy) / fy * zc, zc], -1).reshape(-1, 3)
    base_points = se3.transform_points(camera_to_base, camera_points)
    keep = (finite.ravel() & jnp.all(base_points >= box_min, -1)
            & jnp.all(base_points <= box_max, -1))
    return composite, base_points, keep


@jax.jit
def composite_frames(depth, empty, remove_mask, keep_mask, object_depth, offsets, intrinsics,
                     camera_to_base, box_min, box_max, foreground_threshold):
    """Composites a chunk of C frames (vmapped).

    depth: [C, H, W] source depth, metres (0 = no reading); empty: [H, W] empty-workspace
    depth; remove_mask: [C, H, W] bool, pixels of the substituted object(s); keep_mask:
    [C, H, W] bool, pixels of other objects (not arm, not moved); object_depth: [C, H, W]
    render of S_j at T_j(t) (+inf = miss); offsets: [C, 3] camera-frame t of T^g_t;
    intrinsics: [3, 3]; camera_to_base: [4, 4]; box_min, box_max: [3] workspace box in
    the base frame; foreground_threshold: metres of depth change that count as foreground.

    Returns composite depth [C, H, W] (+inf = nothing), base-frame points [C, H*W, 3] and
    keep [C, H*W] bool (finite and inside the box).
    """
    one = lambda d, r, k, o, t: _composite_one(d, empty, r, k, o, t, intrinsics,
                                               camera_to_base, box_min, box_max,
                                               foreground_threshold)
    return jax.vmap(one)(depth, remove_mask, keep_mask, object_depth, offsets)


class SourceFrames:
    """The source episode decoded once and shared by every substitution: depth as
    uint16 sensor units (exact, half the memory of float32) and the masks to remove
    (the substituted objects) and to keep still (every other object). Memory: one
    episode, [L, H, W] x (2 + 1 + 1) bytes."""

    def __init__(self, demo, object_names: str | Sequence[str], max_frames: int = 0):
        """object_names: the substituted object(s), whose pixels are removed."""
        names = {object_names} if isinstance(object_names, str) else set(object_names)
        self.demo = demo
        self.object_names = names
        self.length = min(demo.num_frames, max_frames) if max_frames else demo.num_frames
        scale = demo.camera.depth_scale
        self.depth_units = np.stack([np.round(demo.depth(t) / scale).astype(np.uint16)
                                     for t in range(self.length)])
        shape = self.depth_units.shape
        self.remove = np.zeros(shape, bool)
        self.keep = np.zeros(shape, bool)
        for name in demo.objects:
            target = self.remove if name in names else self.keep
            for t in range(self.length):
                target[t] |= demo.mask(name, t)

    def depth(self, frames: np.ndarray) -> np.ndarray:
        """[C] frame indices -> [C, H, W] float32 metres."""
        return self.depth_units[frames].astype(np.float32) * np.float32(
            self.demo.camera.depth_scale)


def workspace_box(box: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
    """The crop box x0,x1,y0,y1,z0,z1 (base frame, m) -> (min [3], max [3]); empty: no crop."""
    if not box:
        return np.full(3, -np.inf, np.float32), np.full(3, np.inf, np.float32)
    if len(box) != 6 or any(box[2 * i] >= box[2 * i + 1] for i in range(3)):
        raise GenerationError(f"workspace: expected x0,x1,y0,y1,z0,z1 with each min < max, "
                              f"got {list(box)}")
    box = np.asarray(box, np.float32)
    return box[0::2], box[1::2]


def crop_box(config: GenerationConfig) -> tuple[np.ndarray, np.ndarray]:
    """The workspace box of config, its floor raised to config.table_margin above the
    table top (z = 0 in the base frame) when that is set."""
    box_min, box_max = workspace_box(config.workspace)
    if config.table_margin > 0:
        box_min = box_min.copy()
        box_min[2] = max(float(box_min[2]), config.table_margin)
    return box_min, box_max


def composite_chunks(frames: SourceFrames,
                     objects: Sequence[tuple[ObjectRenderer, np.ndarray]],
                     offsets: np.ndarray, config: GenerationConfig,
                     timings: dict | None = None,
                     frame_indices: Sequence[int] | None = None) -> Iterator[tuple]:
    """Step 4 up to the crop, chunk by chunk. objects: (renderer, [L, 4, 4] poses ->
    camera) of every substituted object; none: the source scene minus the removed
    objects. frame_indices: only these frames (default all). Yields (frame indices
    [C], composite depth [C, H, W], base points [C, H*W, 3], keep [C, H*W]) as numpy
    arrays."""
    camera = frames.demo.camera
    box_min, box_max = crop_box(config)
    empty = jnp.asarray(frames.demo.empty_depth, jnp.float32)
    intrinsics = jnp.asarray(camera.intrinsics, jnp.float32)
    c2b = jnp.asarray(camera.T_c2b, jnp.float32)
    timings = timings if timings is not None else {}
    size = config.chunk_frames
    order = (np.arange(frames.length) if frame_indices is None
             else np.asarray(frame_indices, np.int64))
    for start in range(0, len(order), size):
        began = time.perf_counter()
        real = order[start:start + size]
        # Pad the last chunk to the jitted chunk size, so there is one compilation.
        index = np.concatenate([real, np.full(size - len(real), real[-1])])
        drawn = np.full((size, camera.height, camera.width), np.inf, np.float32)
        for renderer, poses in objects:
            for i, t in enumerate(real):
                drawn[i] = np.minimum(drawn[i], renderer.render(poses[t]))
        rendered = time.perf_counter()
        composite, points, keep = composite_frames(
            jnp.asarray(frames.depth(index)), empty, jnp.asarray(frames.remove[index]),
            jnp.asarray(frames.keep[index]), jnp.asarray(drawn),
            jnp.asarray(offsets[index], jnp.float32), intrinsics, c2b, box_min, box_max,
            config.foreground_threshold)
        out = (real, np.asarray(composite)[:len(real)], np.asarray(points)[:len(real)],
               np.asarray(keep)[:len(real)])
        done = time.perf_counter()
        timings["render"] = timings.get("render", 0.0) + rendered - began
        timings["composite"] = timings.get("composite", 0.0) + done - rendered
        yield out


def observe_episode(frames: SourceFrames, objects: Sequence[tuple[ObjectRenderer, np.ndarray]],
                    offsets, config: GenerationConfig, timings: dict | None = None,
                    seed: int = 0, pool: sampling.SamplerPool | None = None) -> np.ndarray:
    """All observations of an episode: [L, N, 3] float32 base-frame points; objects as
    in composite_chunks. With a pool,
    chunk k+1 is composited while the workers downsample chunk k; at most two chunks are
    in flight, so memory stays bounded."""
    timings = timings if timings is not None else {}
    own_pool = pool is None
    pool = pool or sampling.SamplerPool(0)
    out = np.empty((frames.length, config.num_points, 3), np.float32)
    pending: list[tuple[int, object]] = []

    def collect(keep_last: int) -> None:
        began = time.perf_counter()
        while len(pending) > keep_last:
            t, future = pending.pop(0)
            out[t] = future.result()
        timings["sample_wait"] = timings.get("sample_wait", 0.0) + time.perf_counter() - began

    try:
        for real, _, points, keep in composite_chunks(frames, objects, offsets, config,
                                                      timings):
            began = time.perf_counter()
            for i, t in enumerate(real):
                pending.append((int(t), pool.submit(points[i][keep[i]], config.num_points,
                                                    config.sampling, config.oversample,
                                                    seed + int(t))))
            timings["sample"] = timings.get("sample", 0.0) + time.perf_counter() - began
            collect(keep_last=config.chunk_frames)
        collect(keep_last=0)
    finally:
        if own_pool:
            pool.close()
    return out


def cropped_clouds(depths: np.ndarray, demo, config: GenerationConfig) -> list[np.ndarray]:
    """Back-projected, base-frame, workspace-cropped clouds of depth images [C, H, W]
    (m, 0 or inf = no reading), the way generation crops its composites: a composite
    with nothing removed, everything kept still, no object and no offset."""
    camera = demo.camera
    count = len(depths)
    shape = (count, camera.height, camera.width)
    box_min, box_max = crop_box(config)
    depths = np.where(np.isfinite(depths), depths, 0.0).astype(np.float32)
    _, points, keep = composite_frames(
        jnp.asarray(depths), jnp.asarray(demo.empty_depth, jnp.float32),
        jnp.zeros(shape, bool), jnp.ones(shape, bool), jnp.full(shape, jnp.inf, jnp.float32),
        jnp.zeros((count, 3), jnp.float32), jnp.asarray(camera.intrinsics, jnp.float32),
        jnp.asarray(camera.T_c2b, jnp.float32), box_min, box_max,
        config.foreground_threshold)
    points, keep = np.asarray(points), np.asarray(keep)
    return [p[k] for p, k in zip(points, keep)]
