"""Function-aware alignment (paper Sec. III-C): one T~ per annotated functional, the
interpolated sequence T~_0..T~_{L-1}, the camera-space anchor alignment T^, and the new
object pose trajectory T_j(t) = T^_t T_t T~_t.

    keyframes = keyframe_alignments(points, mapped, weights, rigid)   # [F, 4, 4]
    alignments = interpolate_alignments(tstamps, keyframes, L)        # [L, 4, 4]
    poses_j = object_poses(poses_a, alignments, anchors)              # [L, 4, 4]

All functions are jnp and jit/vmap-able. Functionals carry different numbers of points,
so they are stacked padded to the largest count with a 0/1 `weights` mask; a weighted
Kabsch then serves both modes (simple = its translation with R = I).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from shapegen_jax.geometry import se3


def _weighted_mean(points: jnp.ndarray, weights: jnp.ndarray) -> jnp.ndarray:
    """points [..., P, 3], weights [..., P] -> [..., 3]."""
    total = jnp.maximum(jnp.sum(weights, axis=-1, keepdims=True), 1e-12)
    return jnp.sum(points * weights[..., None], axis=-2) / total


def align_simple(points: jnp.ndarray, mapped: jnp.ndarray,
                 weights: jnp.ndarray | None = None) -> jnp.ndarray:
    """The paper's "simple" mode: the translation-only T that moves the centroid of
    W_aj[P] (mapped, in S_j's frame) onto that of P (points, in S_a's frame); rotation
    stays identity because both shapes sit in the canonical orientation.

    points, mapped: [..., P, 3]; weights: [..., P] (1 = real point, 0 = padding).
    Returns [..., 4, 4].
    """
    if weights is None:
        weights = jnp.ones(points.shape[:-1], points.dtype)
    return se3.translation(_weighted_mean(points, weights) - _weighted_mean(mapped, weights))


def align_rigid(points: jnp.ndarray, mapped: jnp.ndarray,
                weights: jnp.ndarray | None = None) -> jnp.ndarray:
    """The "rigid" mode: the proper rigid T minimising sum_i w_i |T mapped_i - points_i|^2
    (weighted Kabsch; the det sign fix keeps it a rotation, never a reflection). Needs 3
    or more non-collinear points; the annotation loader enforces that.

    points, mapped: [..., P, 3]; weights: [..., P]. Returns [..., 4, 4].
    """
    if weights is None:
        weights = jnp.ones(points.shape[:-1], points.dtype)
    centre_p = _weighted_mean(points, weights)
    centre_m = _weighted_mean(mapped, weights)
    p = points - centre_p[..., None, :]
    m = mapped - centre_m[..., None, :]
    covariance = jnp.einsum("...n,...ni,...nj->...ij", weights, m, p)  # sum w m p^T
    u, _, vt = jnp.linalg.svd(covariance)
    v = jnp.swapaxes(vt, -1, -2)
    sign = jnp.sign(jnp.linalg.det(v @ jnp.swapaxes(u, -1, -2)))
    sign = jnp.where(sign == 0, 1.0, sign)
    fix = jnp.ones(sign.shape + (3,), points.dtype).at[..., 2].set(sign)
    rotation = v @ (fix[..., :, None] * jnp.swapaxes(u, -1, -2))
    return se3.from_rotation_translation(
        rotation, centre_p - jnp.einsum("...ij,...j->...i", rotation, centre_m))


@jax.jit
def keyframe_alignments(points: jnp.ndarray, mapped: jnp.ndarray, weights: jnp.ndarray,
                        rigid: jnp.ndarray) -> jnp.ndarray:
    """T~_{t_i} of every functional at once.

    points: [F, P, 3] keypoints P_{t_i} on S_a (canonical, padded); mapped: [F, P, 3]
    their images W_aj[P] on S_j; weights: [F, P]; rigid: [F] bool (mode == "rigid").
    Returns [F, 4, 4].
    """
    return jnp.where(rigid[:, None, None], align_rigid(points, mapped, weights),
                     align_simple(points, mapped, weights))


@jax.jit
def interpolate_alignments_jit(tstamps: jnp.ndarray, keyframes: jnp.ndarray,
                               frames: jnp.ndarray) -> jnp.ndarray:
    """See `interpolate_alignments`; frames: [L] frame indices."""
    count = tstamps.shape[0]
    if count == 1:  # a single functional holds for the whole episode
        return jnp.broadcast_to(keyframes[0], frames.shape + (4, 4))
    t = frames.astype(jnp.float32)
    stamps = tstamps.astype(jnp.float32)
    left = jnp.clip(jnp.searchsorted(stamps, t, side="right") - 1, 0, count - 2)
    span = stamps[left + 1] - stamps[left]
    # Clipping the weight to [0, 1] is what holds T~ constant before the first and
    # after the last tstamp.
    weight = jnp.clip((t - stamps[left]) / span, 0.0, 1.0)
    return se3.interpolate(keyframes[left], keyframes[left + 1], weight)


def interpolate_alignments(tstamps, keyframes: jnp.ndarray, num_frames: int) -> jnp.ndarray:
    """The alignment sequence T~_0..T~_{L-1} from the keyframe alignments: lerp of the
    translations and slerp of the rotations between consecutive tstamps, constant before
    the first and after the last.

    tstamps: [F] strictly increasing ints; keyframes: [F, 4, 4]. Returns [L, 4, 4].
    """
    return interpolate_alignments_jit(jnp.asarray(tstamps, jnp.int32),
                                      jnp.asarray(keyframes, jnp.float32),
                                      jnp.arange(num_frames))


@jax.jit
def anchor_offsets(source_cam: jnp.ndarray, new_cam: jnp.ndarray, anchor_source: jnp.ndarray,
                   anchor_new: jnp.ndarray, weights: jnp.ndarray,
                   anchor_weights: jnp.ndarray, has_anchor: jnp.ndarray) -> jnp.ndarray:
    """The camera-space anchor alignments T^_{t_i} (pour_water: spout onto the rim).

    In the source, the keypoints sat at an offset d = c(source_cam) - c(anchor_source)
    from the anchor (c = centroid). T^ is the translation that restores that offset for
    the new shape and the (possibly substituted and moved) new anchor:
    T^ c(new_cam) = c(anchor_new) + d. Functionals without an anchor get identity.

    source_cam: [F, P, 3] T_t P in camera; new_cam: [F, P, 3] T_t T~ W_aj[P] in camera;
    anchor_source / anchor_new: [F, Q, 3] anchor points in camera, before / after
    substitution; weights: [F, P]; anchor_weights: [F, Q]; has_anchor: [F] bool.
    Returns [F, 4, 4].
    """
    offset = (_weighted_mean(anchor_new, anchor_weights)
              - _weighted_mean(anchor_source, anchor_weights)
              + _weighted_mean(source_cam, weights) - _weighted_mean(new_cam, weights))
    return se3.translation(jnp.where(has_anchor[:, None], offset, 0.0))


@jax.jit
def object_poses(poses: jnp.ndarray, alignments: jnp.ndarray,
                 anchors: jnp.ndarray | None = None) -> jnp.ndarray:
    """T_j(t) = T^_t T_t T~_t. poses: [L, 4, 4] source object -> camera; alignments:
    [L, 4, 4] S_j frame -> S_a frame; anchors: [L, 4, 4] camera-space, or None (= I).
    Returns [L, 4, 4] S_j frame -> camera."""
    out = se3.compose(poses, alignments)
    return out if anchors is None else se3.compose(anchors, out)
