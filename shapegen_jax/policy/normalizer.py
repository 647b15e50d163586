"""DP3's LinearNormalizer ("limits" mode): each dimension's [min, max] over the training
data goes to [-1, 1]. A dimension whose range is below RANGE_EPS (a constant gripper
width, an unused rotation entry) is shifted to start at 0 and not scaled, which is DP3's
guard: scaling it up would turn float noise into full-range targets.

Saved beside the policy's checkpoint and applied at evaluation; a policy used with
another normaliser outputs actions from the wrong range.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Mapping

import numpy as np

from shapegen_jax.errors import DatasetError

RANGE_EPS = 1e-4


@dataclasses.dataclass(frozen=True)
class LinearNormalizer:
    """y = x * scale + offset, per dimension.

    Attributes:
      scale: [D] float32.
      offset: [D] float32.
    """

    scale: np.ndarray
    offset: np.ndarray

    @classmethod
    def fit(cls, data: np.ndarray) -> "LinearNormalizer":
        """data: [N, D] -> the normaliser of its per-dimension limits."""
        data = np.asarray(data, np.float64).reshape(-1, np.shape(data)[-1])
        low, high = data.min(0), data.max(0)
        span = high - low
        flat = span < RANGE_EPS
        scale = np.where(flat, 1.0, 2.0 / np.where(flat, 1.0, span))
        offset = np.where(flat, -low, -1.0 - scale * low)
        return cls(scale.astype(np.float32), offset.astype(np.float32))

    def normalize(self, x):
        """[..., D] -> [..., D] (numpy or jnp)."""
        return x * self.scale + self.offset

    def unnormalize(self, y):
        return (y - self.offset) / self.scale

    @property
    def dim(self) -> int:
        return int(self.scale.shape[0])

    def to_json(self) -> dict:
        return {"scale": self.scale.tolist(), "offset": self.offset.tolist()}

    @classmethod
    def from_json(cls, data: Mapping[str, Any], source: str = "normalizer") -> "LinearNormalizer":
        try:
            scale = np.asarray(data["scale"], np.float32)
            offset = np.asarray(data["offset"], np.float32)
        except (KeyError, TypeError, ValueError):
            raise DatasetError(f"{source}: needs 'scale' and 'offset' lists") from None
        if scale.ndim != 1 or scale.shape != offset.shape or not np.all(scale != 0):
            raise DatasetError(f"{source}: scale and offset must be equal-length, scale "
                               "non-zero")
        return cls(scale, offset)
