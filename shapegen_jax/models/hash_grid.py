"""Multiresolution hash-grid encoding (Instant-NGP, Mueller et al. 2022) as a Flax module.

All levels live in one flat feature table so that a batch of points needs a single
gather, not one per level: on a CPU the per-level gathers and their scatter-add
gradients dominate the step time, and fusing them keeps XLA's work in one kernel.
Coarse levels whose (res + 1)^3 grid fits in the table are indexed densely (one entry
per grid vertex, no collisions); finer levels use the spatial hash of the paper.
"""

from __future__ import annotations

import chex
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

# Primes of the Instant-NGP spatial hash; the first is 1 so that the x coordinate stays
# coherent in memory.
_HASH_PRIMES = np.array([1, 2654435761, 805459861], dtype=np.uint32)

# Offsets of the 8 corners of a voxel, [8, 3].
_CORNERS = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)], dtype=np.int32)


def level_layout(num_levels: int, log2_table_size: int, min_resolution: int,
                 max_resolution: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Static layout of the levels.

    Returns:
      resolutions: [L] int, grid resolution of each level (geometric progression).
      table_sizes: [L] int, entries used by each level.
      offsets: [L] int, start of each level in the flat table.
      dense: [L] bool, whether the level is indexed densely.
    """
    if num_levels < 1:
        raise ValueError("num_levels must be >= 1")
    if num_levels == 1:
        growth = 1.0
    else:
        growth = np.exp((np.log(max_resolution) - np.log(min_resolution)) / (num_levels - 1))
    # The small epsilon keeps float error from flooring the finest level one below max.
    resolutions = np.floor(min_resolution * growth ** np.arange(num_levels) + 1e-6).astype(np.int64)
    max_entries = 2 ** log2_table_size
    dense_entries = (resolutions + 1) ** 3
    dense = dense_entries <= max_entries
    table_sizes = np.where(dense, dense_entries, max_entries)
    offsets = np.concatenate([[0], np.cumsum(table_sizes)[:-1]])
    return resolutions, table_sizes, offsets, dense


class HashGridEncoding(nn.Module):
    """Encodes points of the unit cube as concatenated, trilinearly interpolated
    features from L grids of growing resolution.

    Attributes:
      num_levels: L, number of resolution levels.
      features_per_level: F, features stored per table entry.
      log2_table_size: log2 of T, the most entries a level may use.
      min_resolution: resolution of the coarsest level.
      max_resolution: resolution of the finest level.
      init_scale: features start uniform in [-init_scale, init_scale], as in the paper.
    """

    num_levels: int = 16
    features_per_level: int = 2
    log2_table_size: int = 15
    min_resolution: int = 16
    max_resolution: int = 512
    init_scale: float = 1e-4

    @property
    def output_dim(self) -> int:
        return self.num_levels * self.features_per_level

    @nn.compact
    def __call__(self, points: jax.Array) -> jax.Array:
        """points: [N, 3] in the unit cube (others are clamped onto its border).

        Returns: [N, L * F] features.
        """
        chex.assert_rank(points, 2)
        chex.assert_axis_dimension(points, 1, 3)
        resolutions, table_sizes, offsets, dense = level_layout(
            self.num_levels, self.log2_table_size, self.min_resolution, self.max_resolution)
        total_entries = int(table_sizes.sum())
        table = self.param(
            "table",
            lambda key, shape: jax.random.uniform(key, shape, jnp.float32, -self.init_scale,
                                                  self.init_scale),
            (total_entries, self.features_per_level))

        x = jnp.clip(points, 0.0, 1.0)
        scaled = x[:, None, :] * resolutions[None, :, None].astype(np.float32)  # [N, L, 3]
        # Keep the base vertex inside the grid so that x == 1 interpolates to the last cell.
        base = jnp.clip(jnp.floor(scaled), 0, (resolutions - 1)[None, :, None]).astype(jnp.int32)
        frac = scaled - base  # [N, L, 3]
        corner = base[:, :, None, :] + _CORNERS[None, None]  # [N, L, 8, 3]

        stride = (resolutions + 1).astype(np.int32)
        dense_index = (corner[..., 0] + corner[..., 1] * stride[None, :, None]
                       + corner[..., 2] * (stride ** 2)[None, :, None])
        cu = corner.astype(jnp.uint32)
        hashed = (cu[..., 0] * _HASH_PRIMES[0]) ^ (cu[..., 1] * _HASH_PRIMES[1]) ^ (
            cu[..., 2] * _HASH_PRIMES[2])
        # Hashed levels always hold exactly 2^log2_table_size entries: a mask, not a modulo
        # (integer division is the slowest op in this function on a CPU).
        hash_index = (hashed & np.uint32(2 ** self.log2_table_size - 1)).astype(jnp.int32)
        index = jnp.where(dense[None, :, None], dense_index, hash_index) + offsets[None, :, None]

        # Trilinear weights of the 8 corners, [N, L, 8].
        w = jnp.where(_CORNERS[None, None] == 1, frac[:, :, None, :], 1.0 - frac[:, :, None, :])
        weights = w[..., 0] * w[..., 1] * w[..., 2]
        features = jnp.take(table, index, axis=0)  # [N, L, 8, F]
        encoded = jnp.sum(features * weights[..., None], axis=2)  # [N, L, F]
        return encoded.reshape(points.shape[0], self.output_dim)
