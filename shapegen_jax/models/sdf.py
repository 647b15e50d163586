"""Neural signed distance functions f(x) in the unit-cube frame of a shape.

Two architectures, chosen by `SDFModelConfig.kind`:
  * "hash_grid": a multiresolution hash-grid encoding and a tiny MLP (Instant-NGP), the
    paper's choice and the default;
  * "pe_mlp": a plain MLP on NeRF-style positional encodings, slower to fit but smooth
    everywhere, kept as a baseline.

Both are differentiable in x (`jax.grad` of the output gives the surface normal
direction, used by the refinement line search and by warp training), and both are
defined on all of R^3: the encoding sees points clamped onto the padded cube
[-pad, 1 + pad]^3 and the distance to that cube is added back, so a warp that throws a
point out of the cube still gets a gradient pointing home.
"""

from __future__ import annotations

import dataclasses

import chex
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from shapegen_jax.errors import ConfigError
from shapegen_jax.models.hash_grid import HashGridEncoding

# The paper's training grid spans [-0.05, 1.05]^3; the networks cover the same domain.
DOMAIN_PAD = 0.05


@dataclasses.dataclass(frozen=True)
class SDFModelConfig:
    """Architecture of a neural SDF. Field comments say what each knob does."""

    # CPU default, measured (K = 6, batch 8192, 2-core CPU): L = 8 levels of F = 4
    # features cost 0.39 CPU-s per step against 0.67 for Instant-NGP's 16 x 2, for the
    # same feature width: the gathers, not the feature loads, are what a CPU pays for.
    kind: str = "hash_grid"  # "hash_grid" (Instant-NGP) or "pe_mlp" (positional encoding).
    num_levels: int = 8  # hash grid: resolution levels L (Instant-NGP: 16).
    features_per_level: int = 4  # hash grid: features F per level (Instant-NGP: 2).
    log2_table_size: int = 15  # hash grid: log2 of entries per level T.
    min_resolution: int = 16  # hash grid: coarsest resolution.
    max_resolution: int = 512  # hash grid: finest resolution.
    hidden_dim: int = 64  # width of the MLP head.
    num_hidden_layers: int = 2  # hidden layers of the MLP head.
    num_frequencies: int = 8  # pe_mlp: octaves of the positional encoding.

    def __post_init__(self):
        if self.kind not in ("hash_grid", "pe_mlp"):
            raise ConfigError(f"sdf kind: '{self.kind}' is not one of hash_grid, pe_mlp")


def _to_encoding_domain(points: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Maps [N, 3] unit-cube points into [0, 1]^3 of the padded domain.

    Returns the mapped, clamped points [N, 3] and each point's distance [N] to the padded
    cube (0 inside it).
    """
    lo, hi = -DOMAIN_PAD, 1.0 + DOMAIN_PAD
    clamped = jnp.clip(points, lo, hi)
    outside = points - clamped
    # Safe norm: the gradient of sqrt at 0 is infinite, and most points are inside.
    sq = jnp.sum(outside ** 2, axis=-1)
    distance = jnp.where(sq > 0, jnp.sqrt(jnp.where(sq > 0, sq, 1.0)), 0.0)
    return (clamped - lo) / (hi - lo), distance


class HashGridSDF(nn.Module):
    """Hash-grid encoding followed by a tiny ReLU MLP.

    The raw coordinates are concatenated to the features: they give the MLP a smooth
    global term, which keeps the field sane between training samples far from the surface.
    """

    config: SDFModelConfig

    @nn.compact
    def __call__(self, points: jax.Array) -> jax.Array:
        """points: [N, 3] unit-cube frame. Returns sdf: [N]."""
        chex.assert_rank(points, 2)
        c = self.config
        x, outside = _to_encoding_domain(points)
        features = HashGridEncoding(
            num_levels=c.num_levels, features_per_level=c.features_per_level,
            log2_table_size=c.log2_table_size, min_resolution=c.min_resolution,
            max_resolution=c.max_resolution, name="encoding")(x)
        h = jnp.concatenate([features, 2.0 * x - 1.0], axis=-1)
        for i in range(c.num_hidden_layers):
            h = nn.relu(nn.Dense(c.hidden_dim, name=f"hidden_{i}")(h))
        sdf = nn.Dense(1, name="out")(h)[:, 0]
        return sdf + outside


class PositionalEncodingSDF(nn.Module):
    """MLP on [x, sin(2^k pi x), cos(2^k pi x)] with softplus activations."""

    config: SDFModelConfig

    @nn.compact
    def __call__(self, points: jax.Array) -> jax.Array:
        """points: [N, 3] unit-cube frame. Returns sdf: [N]."""
        chex.assert_rank(points, 2)
        c = self.config
        x, outside = _to_encoding_domain(points)
        x = 2.0 * x - 1.0
        freqs = (2.0 ** np.arange(c.num_frequencies)) * np.pi  # [Q]
        angles = (x[:, :, None] * freqs[None, None, :]).reshape(x.shape[0], -1)
        h = jnp.concatenate([x, jnp.sin(angles), jnp.cos(angles)], axis=-1)
        for i in range(c.num_hidden_layers):
            # Softplus with a high beta behaves like ReLU but keeps second derivatives.
            h = nn.softplus(100.0 * nn.Dense(c.hidden_dim, name=f"hidden_{i}")(h)) / 100.0
        sdf = nn.Dense(1, name="out")(h)[:, 0]
        return sdf + outside


def make_sdf_model(config: SDFModelConfig) -> nn.Module:
    """The Flax module that `config.kind` names."""
    if config.kind == "hash_grid":
        return HashGridSDF(config)
    return PositionalEncodingSDF(config)
