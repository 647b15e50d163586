"""A ManiFlow-style point-cloud policy: Flax modules only (training is in
training/fit_policy.py).

    model = FlowPolicy(PolicyModelConfig())
    velocity = model.apply(params, noisy_actions [Tp, A], t [], dt [],
                           points [To, N, 3], state [To, S])          # -> [Tp, A]

Observation tokens (ManiFlow's encoder): DP3's point MLP (3 -> 32 -> 64 -> 128, LayerNorm
+ ReLU) applied per point (to xyz, or with `point_frequencies` > 0 to xyz and their
sinusoids: `point_features`), with no max-pool, so each point of each of the To frames
is a token; the state MLP's output (-> 64) is concatenated on every token of its frame, and a
linear layer projects to the width. `encoder="maxpool"` is DP3's global variant: one
token per frame, the max over its points.

Action transformer (DiTX): Tp action tokens; each block is adaLN-Zero (shift, scale and
a gate per sub-layer, regressed from the conditioning and initialised to zero, so a
fresh block is the identity): self-attention over the action tokens, cross-attention
(query/key LayerNorm) to the observation tokens, and an MLP. The conditioning is the sum
of two sinusoidal + MLP embeddings, one of the flow time t and one of the step size dt
(consistency training). The output layer is zero-initialised, so a fresh policy predicts
zero velocity.

Sizes: the CPU default is 4 layers, width 128, 4 heads (about 1.6 M parameters with
the encoder); ManiFlow's paper size is 12 x 768, 8 heads (`PAPER_SIZE`).
"""

from __future__ import annotations

import dataclasses
import math

import flax.linen as nn
import jax.numpy as jnp

from shapegen_jax.errors import ConfigError


PREDICTIONS = ("velocity", "sample")
# Where a sample prediction is turned into a velocity, 1 - t is kept at or above
# 1 - MAX_T: the flow rows draw t <= 0.999 and Euler steps t <= 1 - 1 / steps, but the
# consistency teacher runs at t + dt up to 1 (where its velocity is multiplied by
# 1 - (t + dt), so the bound only keeps it finite).
MAX_T = 0.999


@dataclasses.dataclass(frozen=True)
class PolicyModelConfig:
    """The policy network's shape."""

    width: int = 128  # token width of the action transformer.
    depth: int = 4  # DiTX blocks.
    heads: int = 4  # attention heads.
    mlp_ratio: float = 4.0  # hidden width of each block's MLP / width.
    state_width: int = 64  # state MLP output, concatenated on every point token.
    encoder: str = "tokens"  # tokens (ManiFlow: a token per point) | maxpool (DP3: one per frame).
    point_frequencies: int = 0  # sinusoidal features of each coordinate, wavelengths 1 m / 2^k, k < this (0: DP3's raw xyz).
    action_dim: int = 10  # A: the zarr's pose rows.
    prediction: str = "velocity"  # what the last layer outputs: velocity (ManiFlow: v = x1 - x0) | sample (x1, turned into v = (x1 - x_t) / (1 - t)).

    def __post_init__(self):
        if self.prediction not in PREDICTIONS:
            raise ConfigError(f"prediction: unknown '{self.prediction}'; known: "
                              + ", ".join(PREDICTIONS))


PAPER_SIZE = {"width": 768, "depth": 12, "heads": 8}  # ManiFlow's released size.


def timestep_embedding(t, dim: int, max_period: float = 10000.0):
    """Sinusoidal embedding of t [...] (in [0, 1], scaled by 1000 as DiT does) -> [..., dim]."""
    half = dim // 2
    freqs = jnp.exp(-math.log(max_period) * jnp.arange(half, dtype=jnp.float32) / half)
    args = 1000.0 * jnp.asarray(t, jnp.float32)[..., None] * freqs
    return jnp.concatenate([jnp.cos(args), jnp.sin(args)], -1)


def point_features(points, frequencies: int):
    """points [..., 3] (m) -> [..., 3 + 6 * frequencies]: xyz and, per coordinate,
    sin and cos at wavelengths 1 m, 1/2 m, ... 1/2^(frequencies-1) m.

    Why: DP3's first layer is Dense then LayerNorm, and with its zero-initialised bias
    LN(W p) = LN(W (a p)) for every a > 0, so at the start a point's features say only
    its direction from the base origin, not its distance; the rim of a mug 1 cm further
    away looks the same. Sinusoids of the coordinates are not scale-invariant, and their
    short wavelengths resolve millimetres (NeRF's positional encoding)."""
    if frequencies <= 0:
        return points
    scales = 2.0 * math.pi * 2.0 ** jnp.arange(frequencies, dtype=jnp.float32)  # [F]
    angles = points[..., :, None] * scales                                       # [..., 3, F]
    flat = angles.reshape(points.shape[:-1] + (3 * frequencies,))
    return jnp.concatenate([points, jnp.sin(flat), jnp.cos(flat)], -1)


class TimeEmbedding(nn.Module):
    width: int

    @nn.compact
    def __call__(self, t):
        h = timestep_embedding(t, 256)
        h = nn.silu(nn.Dense(self.width)(h))
        return nn.Dense(self.width)(h)


class PointEncoder(nn.Module):
    """points [To, N, 3], state [To, S] -> observation tokens [To * N, width] (tokens)
    or [To, width] (maxpool)."""

    config: PolicyModelConfig

    @nn.compact
    def __call__(self, points, state):
        h = point_features(points, self.config.point_frequencies)
        for features in (32, 64, 128):
            h = nn.relu(nn.LayerNorm()(nn.Dense(features)(h)))            # [To, N, 128]
        if self.config.encoder == "maxpool":
            h = jnp.max(h, axis=1, keepdims=True)                         # [To, 1, 128]
        elif self.config.encoder != "tokens":
            raise ValueError(f"encoder: '{self.config.encoder}' unknown; use tokens or maxpool")
        s = nn.relu(nn.Dense(self.config.state_width)(state))
        s = nn.Dense(self.config.state_width)(s)                           # [To, 64]
        s = jnp.broadcast_to(s[:, None], h.shape[:2] + s.shape[-1:])
        tokens = nn.Dense(self.config.width)(jnp.concatenate([h, s], -1))
        tokens = nn.LayerNorm()(tokens)
        return tokens.reshape(-1, self.config.width)


def _modulate(x, shift, scale):
    return x * (1.0 + scale) + shift


class DiTXBlock(nn.Module):
    """x [Tp, W], context [M, W], c [W] -> [Tp, W]."""

    width: int
    heads: int
    mlp_ratio: float

    @nn.compact
    def __call__(self, x, context, c):
        mod = nn.Dense(9 * self.width, kernel_init=nn.initializers.zeros)(nn.silu(c))
        (shift1, scale1, gate1, shift2, scale2, gate2,
         shift3, scale3, gate3) = jnp.split(mod, 9, axis=-1)
        norm = lambda: nn.LayerNorm(use_scale=False, use_bias=False)  # noqa: E731
        h = _modulate(norm()(x), shift1, scale1)
        x = x + gate1 * nn.MultiHeadDotProductAttention(num_heads=self.heads,
                                                        qkv_features=self.width)(h)
        h = _modulate(norm()(x), shift2, scale2)
        head = self.width // self.heads
        q = nn.LayerNorm()(nn.DenseGeneral((self.heads, head))(h))          # [Tp, H, d]
        k = nn.LayerNorm()(nn.DenseGeneral((self.heads, head))(context))    # [M, H, d]
        v = nn.DenseGeneral((self.heads, head))(context)
        attended = nn.dot_product_attention(q, k, v)                        # [Tp, H, d]
        x = x + gate2 * nn.DenseGeneral(self.width, axis=(-2, -1))(attended)
        h = _modulate(norm()(x), shift3, scale3)
        h = nn.Dense(int(self.mlp_ratio * self.width))(h)
        x = x + gate3 * nn.Dense(self.width)(nn.gelu(h))
        return x


class FlowPolicy(nn.Module):
    """The velocity field v(x_t, t, dt | observation) of a flow policy.

    With config.prediction "sample" the network outputs its estimate of the clean chunk
    x1 and returns the velocity that reaches it, (x1 - x_t) / (1 - t). Why: measured on
    one 100-frame hang_mug demo (relative rows), the velocity parameterisation fits its
    chunks no closer than 6-7 mm at the eighth executed row, however long it trains
    (10000 steps), while the same network predicting x1 fits them to about 4 mm
    (README, "Policies"): at small t a velocity network must reproduce its own input
    noise, x1 - x0 = x1 - x_t."""

    config: PolicyModelConfig

    @nn.compact
    def __call__(self, actions, t, dt, points, state):
        """actions [Tp, A] (the noisy x_t), t [], dt [], points [To, N, 3], state [To, S]
        -> velocity [Tp, A]."""
        cfg = self.config
        context = PointEncoder(cfg)(points, state)
        c = TimeEmbedding(cfg.width)(t) + TimeEmbedding(cfg.width)(dt)
        horizon = actions.shape[0]
        position = self.param("action_position", nn.initializers.normal(0.02),
                              (horizon, cfg.width))
        x = nn.Dense(cfg.width)(actions) + position
        for _ in range(cfg.depth):
            x = DiTXBlock(cfg.width, cfg.heads, cfg.mlp_ratio)(x, context, c)
        shift, scale = jnp.split(
            nn.Dense(2 * cfg.width, kernel_init=nn.initializers.zeros)(nn.silu(c)), 2, -1)
        x = _modulate(nn.LayerNorm(use_scale=False, use_bias=False)(x), shift, scale)
        out = nn.Dense(cfg.action_dim, kernel_init=nn.initializers.zeros)(x)
        if cfg.prediction == "sample":
            return (out - actions) / (1.0 - jnp.minimum(t, MAX_T))
        return out
