"""Rigid transforms in numpy, for host-side code (the world, demo loading, planning
glue). The jnp versions, for jitted code, are in se3.py.

Conventions as everywhere: a transform is a [4, 4] array (or a stack [..., 4, 4]) that
maps column points, p' = R p + t; point sets are rows, [N, 3].
"""

from __future__ import annotations

import numpy as np


def pose(rotation: np.ndarray, translation) -> np.ndarray:
    """rotation [3, 3], translation [3] -> [4, 4]."""
    out = np.eye(4)
    out[:3, :3] = rotation
    out[:3, 3] = translation
    return out


def invert(transform: np.ndarray) -> np.ndarray:
    """Inverse of rigid transforms [..., 4, 4] (transpose the rotation; no matrix
    inverse, so it stays exactly rigid)."""
    rot = np.swapaxes(transform[..., :3, :3], -1, -2)
    out = np.zeros_like(transform)
    out[..., :3, :3] = rot
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", rot, transform[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


def apply(transform: np.ndarray, points: np.ndarray) -> np.ndarray:
    """One transform [4, 4] on points [..., 3] -> [..., 3]."""
    return points @ transform[:3, :3].T + transform[:3, 3]


def apply_frames(poses: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Per-frame transforms [F, 4, 4] on points [N, 3] (the same points every frame) or
    [F, N, 3] (each frame its own) -> [F, N, 3]."""
    return points @ np.swapaxes(poses[:, :3, :3], 1, 2) + poses[:, None, :3, 3]


def rot_z(angle: float) -> np.ndarray:
    """[3, 3] rotation about +z by angle (rad)."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rot_y(angle: float) -> np.ndarray:
    """[3, 3] rotation about +y by angle (rad): +x tips toward -z for angle > 0."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def matrix_to_quaternion(rotation: np.ndarray) -> np.ndarray:
    """[..., 3, 3] -> unit quaternions [..., 4] (wxyz, w >= 0), float64: se3's Shepperd
    method (the largest pivot per row, accurate near 180 degrees)."""
    r = np.asarray(rotation, np.float64)
    m00, m11, m22 = r[..., 0, 0], r[..., 1, 1], r[..., 2, 2]
    pivots = np.stack([1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22,
                       1 - m00 - m11 + m22], -1)
    candidates = np.stack([
        np.stack([pivots[..., 0], r[..., 2, 1] - r[..., 1, 2], r[..., 0, 2] - r[..., 2, 0],
                  r[..., 1, 0] - r[..., 0, 1]], -1),
        np.stack([r[..., 2, 1] - r[..., 1, 2], pivots[..., 1], r[..., 0, 1] + r[..., 1, 0],
                  r[..., 0, 2] + r[..., 2, 0]], -1),
        np.stack([r[..., 0, 2] - r[..., 2, 0], r[..., 0, 1] + r[..., 1, 0], pivots[..., 2],
                  r[..., 1, 2] + r[..., 2, 1]], -1),
        np.stack([r[..., 1, 0] - r[..., 0, 1], r[..., 0, 2] + r[..., 2, 0],
                  r[..., 1, 2] + r[..., 2, 1], pivots[..., 3]], -1)], -2)
    best = np.argmax(pivots, axis=-1)
    q = np.take_along_axis(candidates, best[..., None, None], axis=-2)[..., 0, :]
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., :1] < 0, -q, q)


def quaternion_to_matrix(quaternion: np.ndarray) -> np.ndarray:
    """[..., 4] (wxyz, any norm > 0) -> [..., 3, 3] float64."""
    q = np.asarray(quaternion, np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def slerp(q0: np.ndarray, q1: np.ndarray, weight) -> np.ndarray:
    """se3.slerp in float64: unit quaternions [..., 4] (wxyz) at weight [...], along the
    shorter arc, normalised lerp where the two are within ~0.06 degrees."""
    q0, q1 = np.asarray(q0, np.float64), np.asarray(q1, np.float64)
    weight = np.asarray(weight, np.float64)[..., None]
    dot = np.sum(q0 * q1, axis=-1, keepdims=True)
    q1 = np.where(dot < 0, -q1, q1)
    dot = np.abs(dot)
    close = dot > 1.0 - 1e-6
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    sin_theta = np.where(close, 1.0, np.sin(theta))
    w0 = np.where(close, 1.0 - weight, np.sin((1.0 - weight) * theta) / sin_theta)
    w1 = np.where(close, weight, np.sin(weight * theta) / sin_theta)
    q = w0 * q0 + w1 * q1
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def interpolate(transform0: np.ndarray, transform1: np.ndarray, weight) -> np.ndarray:
    """se3.interpolate in float64: [..., 4, 4] at weight [...]: lerp of the translations,
    slerp of the rotations."""
    weight = np.asarray(weight, np.float64)
    q = slerp(matrix_to_quaternion(transform0[..., :3, :3]),
              matrix_to_quaternion(transform1[..., :3, :3]), weight)
    out = np.zeros(np.broadcast_shapes(np.shape(transform0), weight.shape + (4, 4)))
    out[..., :3, :3] = quaternion_to_matrix(q)
    out[..., :3, 3] = ((1.0 - weight)[..., None] * transform0[..., :3, 3]
                       + weight[..., None] * transform1[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out
