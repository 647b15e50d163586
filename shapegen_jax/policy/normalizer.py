"""DP3's LinearNormalizer ("limits" mode): each dimension's [min, max] over the training
data goes to [-1, 1]. A dimension whose range is below RANGE_EPS (a constant gripper
width, an unused rotation entry) is shifted to start at 0 and not scaled, which is DP3's
guard: scaling it up would turn float noise into full-range targets.

`fit(chunks, event_dims=2)` gives each slot of an action chunk [W, Tp, A] its own limits
(scale [Tp, A]): relative chunks (policy/dataset.py) grow with the slot, one step ahead
spanning about 2 cm and fifteen about 25 cm, so per-dimension limits would spend the
network's resolution on the far slots and leave the near ones, which are executed
first, a few percent of [-1, 1].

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
    """y = x * scale + offset, per dimension (per trailing [..., D] entry).

    Attributes:
      scale: [D] (or [Tp, D]) float32.
      offset: same shape.
    """

    scale: np.ndarray
    offset: np.ndarray

    @classmethod
    def fit(cls, data: np.ndarray, event_dims: int = 1) -> "LinearNormalizer":
        """data: [N, ..., D] -> the normaliser of the limits of each of its trailing
        `event_dims` axes' entries (1: per dimension, D; 2: per slot and dimension)."""
        data = np.asarray(data, np.float64)
        data = data.reshape((-1,) + data.shape[data.ndim - event_dims:])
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
        return int(self.scale.shape[-1])

    def to_json(self) -> dict:
        return {"scale": self.scale.tolist(), "offset": self.offset.tolist()}

    @classmethod
    def from_json(cls, data: Mapping[str, Any], source: str = "normalizer") -> "LinearNormalizer":
        try:
            scale = np.asarray(data["scale"], np.float32)
            offset = np.asarray(data["offset"], np.float32)
        except (KeyError, TypeError, ValueError):
            raise DatasetError(f"{source}: needs 'scale' and 'offset' lists") from None
        if scale.ndim not in (1, 2) or scale.shape != offset.shape or not np.all(scale != 0):
            raise DatasetError(f"{source}: scale and offset must be equal-shaped lists (or "
                               "lists of lists), scale non-zero")
        return cls(scale, offset)
