"""Approach clearance: a correction of the corrected actions on the way in (not in the
paper; GenerationConfig.approach_clearance, 0 turns it off).

Gripper action correction moves the whole trajectory by T^g_t so that the grasp lands on
W_aj(x_g). On the way in, though, the source demo's open fingers pass the source
object's surface with the source object's margins; around a thicker or larger S_j the
same path can brush it (a -y fingertip 2.7 mm into a kettle handle's top, in the
realism replays). This module finds, per approach frame, the smallest extra base-frame
translation of the end effector that keeps both open finger boxes `margin` away from
S_j's surface points without going down (the table is below), smooths it over frames
and fades it out before the fingers close, so the grasp itself stays the paper's.

    window = approach_window(widths, poses_a)           # the approach: frames [0, window)
    points = surface_points(mesh_j, actions_j, poses_j_b, window)          # [P, 3]
    push = approach_push(actions_j, widths, poses_j_b, points, margin, fingers, window)

Clearance is measured from S_j's surface points to the finger boxes (exact box SDF), so
it needs no SDF of S_j: a mesh from any source serves. A finger wholly inside a thick
wall would hold no surface point; the mm-scale brushes this corrects never do.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import trimesh
from scipy.spatial import cKDTree


# Object motion above this (m, or about rad for a rotation matrix entry) marks the lift:
# the source object is held.
_LIFT_MOVE = 1e-3
# A width change below this (m) is a plateau, not closing.
_WIDTH_STEP = 1e-4
# Surface points farther than this from the EE origin (m) cannot meet a finger of a
# gripper up to 0.15 m across and 0.1 m long.
_REACH = 0.12
# Newton steps per frame: a flat contact needs one, an edge or corner a few more.
_NEWTON_STEPS = 8
# Frames that take Newton steps go in batches of a multiple of this (fewer compiles).
_BATCH = 16


@dataclasses.dataclass(frozen=True)
class FingerGeometry:
    """The two finger boxes of a parallel gripper, in the end-effector frame: z is the
    approach direction, y the closing direction (inner faces at y = +-width/2).

    Attributes:
      size: (x, y, z) box extents in metres (depth, thickness, length).
      tip_reach: how far past the TCP the fingertips reach along z (m).
    """

    size: tuple[float, float, float]
    tip_reach: float


def approach_window(widths: np.ndarray, poses_a: np.ndarray) -> int:
    """The first frame of the closing before the grasp; the approach is [0, that).

    widths: [L] gripper widths (m); poses_a: [L, 4, 4] S_a -> camera. The lift is the
    first frame S_a has moved; the closing is the strictly narrowing run of widths that
    first reaches the width held at the lift. No lift: the whole episode (L)."""
    widths = np.asarray(widths, np.float64)
    poses = np.asarray(poses_a, np.float64)
    moved = (np.linalg.norm(poses[:, :3, 3] - poses[:1, :3, 3], axis=1) > _LIFT_MOVE) | (
        np.abs(poses[:, :3, :3] - poses[:1, :3, :3]).max(axis=(1, 2)) > _LIFT_MOVE)
    if not moved.any():
        return len(widths)
    lift = int(np.argmax(moved))
    closed = int(np.argmax(widths[:lift + 1] <= widths[lift] + _WIDTH_STEP))
    start = closed
    while start > 0 and widths[start - 1] > widths[start] + _WIDTH_STEP:
        start -= 1
    return start


def _box_sdf(points: jnp.ndarray, half: jnp.ndarray) -> jnp.ndarray:
    """Signed distance of points [..., 3] (box frame) to a box of half extents [3]."""
    q = jnp.abs(points) - half
    squared = jnp.sum(jnp.maximum(q, 0.0) ** 2, axis=-1)
    # sqrt's gradient at 0 is inf (NaN through the where): take it only where positive.
    safe = jnp.where(squared > 0, squared, 1.0)
    outside = jnp.where(squared > 0, jnp.sqrt(safe), 0.0)
    return outside + jnp.minimum(q.max(-1), 0.0)


def finger_clearance(action: jnp.ndarray, width: jnp.ndarray, points_b: jnp.ndarray,
                     size: jnp.ndarray, tip_reach: float) -> jnp.ndarray:
    """Smallest signed distance (m) from surface points [P, 3] (base frame) to the two
    finger boxes of an end effector at action [4, 4] (EE -> base) opened to width (m)."""
    local = (points_b - action[:3, 3]) @ action[:3, :3]          # [P, 3] EE frame
    z_centre = tip_reach - 0.5 * size[2]
    def side(sign):
        centre = jnp.stack([0.0, sign * (0.5 * width + 0.5 * size[1]), z_centre])
        return _box_sdf(local - centre, 0.5 * size).min()
    return jnp.minimum(side(1.0), side(-1.0))


def _posed(points: jnp.ndarray, pose: jnp.ndarray) -> jnp.ndarray:
    """[P, 3] by a [4, 4] pose."""
    return points @ pose[:3, :3].T + pose[:3, 3]


@jax.jit
def _clearances(actions, widths, object_poses, points, size, tip_reach):
    """finger_clearance per frame [F]; object_poses: [F, 4, 4] S_j -> base; points:
    [P, 3] S_j's frame."""
    def one(action, width, pose):
        return finger_clearance(action, width, _posed(points, pose), size, tip_reach)
    return jax.vmap(one)(actions, widths, object_poses)


@jax.jit
def _pushes(actions, widths, object_poses, points, start, margin, size, tip_reach):
    """Per frame, the base-frame translation [F, 3] that brings finger_clearance up to
    margin from `start` [F, 3]: Newton steps along the clearance's gradient (the box
    normal at the nearest surface point), a fixed number of them, each projected onto
    z >= 0. A push never goes down: the table is below (base +z is up), and S_j's
    surface alone does not see it, so a finger under a kettle's handle was pushed into
    the table (13 fpfh_nn serve_kettle replays, before the projection)."""
    def one(action, width, pose, delta):
        points_b = _posed(points, pose)
        def clearance(d):
            return finger_clearance(action.at[:3, 3].add(d), width, points_b, size,
                                    tip_reach)
        def step(_, d):
            value, grad = jax.value_and_grad(clearance)(d)
            norm2 = jnp.maximum(grad @ grad, 1e-12)
            d = d + jnp.maximum(margin - value, 0.0) * grad / norm2
            return d.at[2].max(0.0)
        return jax.lax.fori_loop(0, _NEWTON_STEPS, step, delta)
    return jax.vmap(one)(actions, widths, object_poses, start)


def _smoothed(push: np.ndarray, sigma: float = 2.0) -> np.ndarray:
    """Gaussian smoothing over frames of [L, 3] (edges held)."""
    radius = int(np.ceil(3 * sigma))
    kernel = np.exp(-0.5 * (np.arange(-radius, radius + 1) / sigma) ** 2)
    padded = np.pad(push, ((radius, radius), (0, 0)), mode="edge")
    return np.stack([np.convolve(padded[:, k], kernel / kernel.sum(), mode="valid")
                     for k in range(3)], 1)


def approach_push(actions: np.ndarray, widths: np.ndarray, object_poses: np.ndarray,
                  points: np.ndarray, margin: float, fingers: FingerGeometry, window: int,
                  fade: int = 8) -> np.ndarray:
    """The base-frame translations [L, 3] to add to the actions' positions.

    actions: [L, 4, 4] EE -> base (already gripper-corrected); widths: [L] (m);
    object_poses: [L, 4, 4] S_j -> base; points: [P, 3] S_j's surface points in its
    frame (`surface_points`); window: approach frames [0, window). Frames from window on
    get 0, and the push fades linearly to 0 over the `fade` frames before it, so the
    fingers close where gripper action correction put them. Pushes are made, smoothed
    over frames, then made again from the smoothed ones (smoothing alone would shave
    the peaks). One jitted pass measures every approach frame; only the frames closer
    than margin (and, the second time, those the smoothing moved) take Newton steps,
    in batches padded to a multiple of _BATCH so that few shapes compile."""
    push = np.zeros((len(actions), 3), np.float32)
    if window <= 0 or margin <= 0:
        return push
    frames = np.arange(window)
    ramp = np.clip((window - frames) / max(fade, 1), 0.0, 1.0)[:, None]
    actions = np.asarray(actions[:window], np.float32)
    widths = np.asarray(widths[:window], np.float32)
    object_poses = np.asarray(object_poses[:window], np.float32)
    size, reach = jnp.asarray(fingers.size, jnp.float32), jnp.float32(fingers.tip_reach)
    points = jnp.asarray(points, jnp.float32)
    before = np.asarray(_clearances(jnp.asarray(actions), jnp.asarray(widths),
                                    jnp.asarray(object_poses), points, size, reach))
    close = before < margin
    if not close.any():
        return push

    def solve(which: np.ndarray, start: np.ndarray) -> np.ndarray:
        index = np.nonzero(which)[0]
        padded = np.resize(index, -(-len(index) // _BATCH) * _BATCH)
        out = start.copy()
        out[index] = np.asarray(_pushes(
            jnp.asarray(actions[padded]), jnp.asarray(widths[padded]),
            jnp.asarray(object_poses[padded]), points, jnp.asarray(start[padded]),
            jnp.float32(margin), size, reach))[:len(index)]
        return out

    first = solve(close, np.zeros((window, 3), np.float32))
    start = (_smoothed(first) * ramp).astype(np.float32)
    second = solve(close | np.any(start != 0, axis=1), start)
    push[:window] = second * ramp
    return push


def surface_points(mesh: trimesh.Trimesh, actions: np.ndarray, object_poses: np.ndarray,
                   window: int, count: int = 8192, candidates: int = 100000,
                   seed: int = 0) -> np.ndarray:
    """[count, 3] points on S_j's surface (its frame) where the approach's open fingers
    pass: `candidates` area-uniform samples, kept within reach of a finger at some
    approach frame, then `count` of them at random (repeated when fewer), so the points
    are dense where clearance is decided and the jitted shapes stay fixed.

    actions: [L, 4, 4] EE -> base; object_poses: [L, 4, 4] S_j -> base."""
    rng = np.random.default_rng(seed)
    samples, _ = trimesh.sample.sample_surface(mesh, candidates, seed=seed)
    samples = np.asarray(samples, np.float64)
    if window > 0:
        # The EE origin in S_j's frame at each approach frame; a finger point lies
        # within _REACH of it, and the pushes are a few mm.
        inverse = np.linalg.inv(np.asarray(object_poses[:window], np.float64))
        origins = np.einsum("fij,fj->fi", inverse[:, :3], np.concatenate(
            [np.asarray(actions[:window, :3, 3], np.float64), np.ones((window, 1))], 1))
        distance, _ = cKDTree(origins).query(samples, distance_upper_bound=_REACH)
        near = np.isfinite(distance)
        if near.any():
            samples = samples[near]
    pick = rng.choice(len(samples), count, replace=len(samples) < count)
    return samples[pick].astype(np.float32)
