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
