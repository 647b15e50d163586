"""SE(3) as 4x4 arrays, in jnp (jit/vmap-able), with quaternions in wxyz order.

Every function takes stacked inputs: a leading batch shape [...] is broadcast, so
`compose(poses [L, 4, 4], offset [4, 4])` works frame by frame without a Python loop.

    T = from_rotation_translation(R, t)          # [..., 4, 4]
    p_world = transform_points(T, p_local)       # [..., N, 3]
    T_t = interpolate(T_a, T_b, w)               # lerp translation, slerp rotation
"""

from __future__ import annotations

import jax.numpy as jnp


def from_rotation_translation(rotation: jnp.ndarray, translation: jnp.ndarray) -> jnp.ndarray:
    """rotation [..., 3, 3], translation [..., 3] -> [..., 4, 4]."""
    rotation = jnp.asarray(rotation)
    translation = jnp.asarray(translation)
    batch = jnp.broadcast_shapes(rotation.shape[:-2], translation.shape[:-1])
    top = jnp.concatenate([jnp.broadcast_to(rotation, batch + (3, 3)),
                           jnp.broadcast_to(translation, batch + (3,))[..., None]], axis=-1)
    bottom = jnp.broadcast_to(jnp.asarray([0.0, 0.0, 0.0, 1.0], top.dtype), batch + (1, 4))
    return jnp.concatenate([top, bottom], axis=-2)


def translation(offset: jnp.ndarray) -> jnp.ndarray:
    """A translation-only transform. offset [..., 3] -> [..., 4, 4]."""
    offset = jnp.asarray(offset)
    return from_rotation_translation(jnp.eye(3, dtype=offset.dtype), offset)


def rotation_part(transform: jnp.ndarray) -> jnp.ndarray:
    """[..., 4, 4] -> [..., 3, 3]."""
    return transform[..., :3, :3]


def translation_part(transform: jnp.ndarray) -> jnp.ndarray:
    """[..., 4, 4] -> [..., 3]."""
    return transform[..., :3, 3]


def compose(*transforms: jnp.ndarray) -> jnp.ndarray:
    """compose(A, B, C) = A @ B @ C (C acts first), broadcast over leading axes."""
    out = jnp.asarray(transforms[0])
    for transform in transforms[1:]:
        out = out @ jnp.asarray(transform)
    return out


def invert(transform: jnp.ndarray) -> jnp.ndarray:
    """Inverse of a rigid transform, exactly (R^T, -R^T t), not a general matrix inverse.
    [..., 4, 4] -> [..., 4, 4]."""
    rotation_t = jnp.swapaxes(rotation_part(transform), -1, -2)
    return from_rotation_translation(
        rotation_t, -jnp.einsum("...ij,...j->...i", rotation_t, translation_part(transform)))


def transform_points(transform: jnp.ndarray, points: jnp.ndarray) -> jnp.ndarray:
    """transform [..., 4, 4] applied to points [..., N, 3] -> [..., N, 3]."""
    rotation = rotation_part(transform)
    return (jnp.einsum("...ij,...nj->...ni", rotation, points)
            + translation_part(transform)[..., None, :])


def rotation_about_axis(axis: jnp.ndarray, angle: jnp.ndarray) -> jnp.ndarray:
    """Rodrigues: axis [..., 3] (any length > 0), angle [...] radians -> [..., 3, 3]."""
    axis = jnp.asarray(axis, jnp.float32)
    axis = axis / jnp.linalg.norm(axis, axis=-1, keepdims=True)
    angle = jnp.asarray(angle, axis.dtype)[..., None, None]
    x, y, z = axis[..., 0], axis[..., 1], axis[..., 2]
    zero = jnp.zeros_like(x)
    skew = jnp.stack([jnp.stack([zero, -z, y], -1), jnp.stack([z, zero, -x], -1),
                      jnp.stack([-y, x, zero], -1)], -2)
    eye = jnp.broadcast_to(jnp.eye(3, dtype=axis.dtype), skew.shape)
    return eye + jnp.sin(angle) * skew + (1.0 - jnp.cos(angle)) * skew @ skew


def matrix_to_quaternion(rotation: jnp.ndarray) -> jnp.ndarray:
    """[..., 3, 3] -> unit quaternions [..., 4] (wxyz, w >= 0).

    Shepperd's method: of the four candidate formulas, each row uses the one with the
    largest pivot (|4 q_k^2|), so it stays accurate near 180-degree rotations.
    """
    r = jnp.asarray(rotation)
    m00, m11, m22 = r[..., 0, 0], r[..., 1, 1], r[..., 2, 2]
    trace = m00 + m11 + m22
    candidates = jnp.stack([
        jnp.stack([1.0 + trace, r[..., 2, 1] - r[..., 1, 2], r[..., 0, 2] - r[..., 2, 0],
                   r[..., 1, 0] - r[..., 0, 1]], -1),
        jnp.stack([r[..., 2, 1] - r[..., 1, 2], 1.0 + m00 - m11 - m22,
                   r[..., 0, 1] + r[..., 1, 0], r[..., 0, 2] + r[..., 2, 0]], -1),
        jnp.stack([r[..., 0, 2] - r[..., 2, 0], r[..., 0, 1] + r[..., 1, 0],
                   1.0 - m00 + m11 - m22, r[..., 1, 2] + r[..., 2, 1]], -1),
        jnp.stack([r[..., 1, 0] - r[..., 0, 1], r[..., 0, 2] + r[..., 2, 0],
                   r[..., 1, 2] + r[..., 2, 1], 1.0 - m00 - m11 + m22], -1),
    ], -2)  # [..., 4 candidates, 4]
    pivots = jnp.stack([1.0 + trace, 1.0 + m00 - m11 - m22, 1.0 - m00 + m11 - m22,
                        1.0 - m00 - m11 + m22], -1)
    best = jnp.argmax(pivots, axis=-1)
    q = jnp.take_along_axis(candidates, best[..., None, None], axis=-2)[..., 0, :]
    q = q / jnp.linalg.norm(q, axis=-1, keepdims=True)
    return jnp.where(q[..., :1] < 0, -q, q)


def quaternion_to_matrix(quaternion: jnp.ndarray) -> jnp.ndarray:
    """[..., 4] (wxyz, any norm > 0) -> [..., 3, 3]."""
    q = jnp.asarray(quaternion)
    q = q / jnp.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return jnp.stack([
        jnp.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        jnp.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        jnp.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def slerp(q0: jnp.ndarray, q1: jnp.ndarray, weight: jnp.ndarray) -> jnp.ndarray:
    """Spherical interpolation of unit quaternions [..., 4] (wxyz) at weight [...] in
    [0, 1], along the shorter arc. Falls back to normalised lerp when the two are
    within ~0.06 degrees, where the sin(theta) denominator loses precision."""
    q0, q1 = jnp.asarray(q0), jnp.asarray(q1)
    weight = jnp.asarray(weight, q0.dtype)[..., None]
    dot = jnp.sum(q0 * q1, axis=-1, keepdims=True)
    q1 = jnp.where(dot < 0, -q1, q1)  # q and -q are the same rotation: take the short way
    dot = jnp.abs(dot)
    close = dot > 1.0 - 1e-6
    theta = jnp.arccos(jnp.clip(dot, -1.0, 1.0))
    sin_theta = jnp.where(close, 1.0, jnp.sin(theta))
    w0 = jnp.where(close, 1.0 - weight, jnp.sin((1.0 - weight) * theta) / sin_theta)
    w1 = jnp.where(close, weight, jnp.sin(weight * theta) / sin_theta)
    q = w0 * q0 + w1 * q1
    return q / jnp.linalg.norm(q, axis=-1, keepdims=True)


def interpolate(transform0: jnp.ndarray, transform1: jnp.ndarray,
                weight: jnp.ndarray) -> jnp.ndarray:
    """Pose between two rigid transforms [..., 4, 4] at weight [...] in [0, 1]: lerp of the
    translations, slerp of the rotations."""
    weight = jnp.asarray(weight, jnp.asarray(transform0).dtype)
    q = slerp(matrix_to_quaternion(rotation_part(transform0)),
              matrix_to_quaternion(rotation_part(transform1)), weight)
    t = ((1.0 - weight)[..., None] * translation_part(transform0)
         + weight[..., None] * translation_part(transform1))
    return from_rotation_translation(quaternion_to_matrix(q), t)


def rigidity_error(transform: jnp.ndarray) -> jnp.ndarray:
    """How far [..., 4, 4] is from SE(3): max of |R^T R - I|, |det R - 1| and |last row -
    (0, 0, 0, 1)|, per matrix [...]. NaN entries give NaN (callers check isfinite)."""
    transform = jnp.asarray(transform)
    rotation = rotation_part(transform)
    gram = jnp.swapaxes(rotation, -1, -2) @ rotation
    orthogonality = jnp.max(jnp.abs(gram - jnp.eye(3)), axis=(-1, -2))
    determinant = jnp.abs(jnp.linalg.det(rotation) - 1.0)
    last_row = jnp.max(jnp.abs(transform[..., 3, :] - jnp.asarray([0.0, 0.0, 0.0, 1.0])),
                       axis=-1)
    return jnp.maximum(jnp.maximum(orthogonality, determinant), last_row)
