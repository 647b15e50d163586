"""Spatial warp W: R^3 -> R^3 between two shapes: the LSTM warper of Deep Implicit
Templates (DIT, Zheng et al. 2021), with the paper's "additional residual connection".

An LSTM cell runs for S steps; step s reads the current point p_s, and a Dense
layer turns its hidden state into a per-axis scale s and translation t, giving
p_{s+1} = (1 + s) * p_s + t. A chain of small point-dependent affine maps deforms space
smoothly, and because the output layer starts at ~1e-5 the warp starts as the identity.

Choices the paper leaves open, and what this module does:

  * Residual connection. DIT feeds [latent code, p_s] to every step: the code is a
    constant, per-shape input. ShapeGen trains one network per shape pair, so there is
    no code; `residual=True` puts the original point x in that slot, feeding
    [p_s, x] to every step. It is a skip connection from the input to every step (like
    DeepSDF's xyz_in_all): later steps see where a point started, not only where the
    earlier steps moved it, so the composed map can depend on x directly.
    `residual=False` is plain DIT without a code (input p_s only).
  * Frame. The warp acts on unit-cube coordinates u, but internally on
    q = 2 (u - 0.5): centring makes the scale (1 + s) act about the cube centre (DIT's
    shapes are centred on the origin), and the factor 2 brings the cube to [-1, 1]^3,
    the scale of DIT's unit-sphere shapes, for which its initialisation is tuned.
  * Initialisation as in DIT: input kernel Kaiming-normal, recurrent kernel orthogonal,
    biases zero except the forget gate. DIT fills the forget slice of BOTH of
    PyTorch's LSTMCell bias vectors (bias_ih, bias_hh) with 1.0, so its forget gate
    starts at a pre-activation bias of 2.0 (sigmoid = 0.88); this cell has one bias
    vector and starts it at 2.0. Output kernel uniform in +-1e-5, output bias zero.
  * DIT clips the gradient reaching each step's hidden state to [-10, 10]; so does this.
  * Pre-alignment (not in the paper). The warp first scales q per axis by a fixed
    vector a (the "prealign" collection, 1 at init): `fit_warp.py` sets it to the ratio
    of the target's bounding-box extents to the source's, so a mug 0.75 as tall as the
    template starts with its rim on the template's rim, not 12 % of the cube below it.
    The LSTM learns the rest, and the regularisers measure its displacement from a q,
    not from q. Real mugs' aspect ratios differ by up to a third; measured alone, the
    pre-alignment changed the real-mug keypoint error by nothing (README).
  * CPD start (not in the paper; `start_centres` > 0). After the scaling, a fixed
    Gaussian RBF field v(y) = sum_m exp(-|y - c_m|^2 / (2 w^2)) W_m moves the point
    further: `fit_warp.py` fits it by non-rigid CPD of the scaled source surface onto the
    target's (geometry/cpd.py), so the warp starts from a coarse global correspondence
    and the LSTM refines it. Centres, weights and width live in the same fixed
    collection; zero weights (the init) are no motion. Measured on the real kettles,
    where CPD alone transfers the spout better than the warps: no gain (README).

Usage:
    model = make_warp_model(WarpModelConfig())
    params = model.init(key, points)                   # points: [N, 3]
    warped, intermediates = model.apply(params, points)   # [N, 3], [4, N, 3]
"""

from __future__ import annotations

import dataclasses

import chex
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from shapegen_jax.errors import ConfigError

# The coarse-to-fine curriculum reads the point after every quarter of the steps (DIT).
NUM_INTERMEDIATES = 4
# DIT's clamp on the gradient of each step's hidden state.
HIDDEN_GRADIENT_CLIP = 10.0
# DIT's forget-gate bias: 1.0 in each of PyTorch's two bias vectors.
FORGET_GATE_BIAS = 2.0
# DIT's output-layer initialisation range.
OUTPUT_INIT_SCALE = 1e-5
# The variable collection of the fixed per-axis pre-alignment scale.
PREALIGN = "prealign"


@dataclasses.dataclass(frozen=True)
class WarpModelConfig:
    """Architecture of a spatial warp. Field comments say what each knob does."""

    hidden_size: int = 64  # LSTM hidden size H (paper/DIT: 512; 64 measured as the CPU default).
    steps: int = 8  # LSTM steps S, a multiple of 4 (paper/DIT: 8).
    residual: bool = True  # feed the original point to every step beside the current one.
    # M: RBF centres of the fixed CPD start field (0: the per-axis scaling alone).
    start_centres: int = 0

    def __post_init__(self):
        if self.hidden_size <= 0:
            raise ConfigError(f"warp model: hidden_size must be positive, got "
                              f"{self.hidden_size}")
        if self.steps <= 0 or self.steps % NUM_INTERMEDIATES:
            raise ConfigError(f"warp model: steps must be a positive multiple of "
                              f"{NUM_INTERMEDIATES}, got {self.steps}")


@jax.custom_vjp
def _clip_gradient(x: jax.Array) -> jax.Array:
    """Identity whose backward pass clips the incoming gradient (DIT's hidden-state hook)."""
    return x


def _clip_gradient_fwd(x):
    return x, None


def _clip_gradient_bwd(_, g):
    return (jnp.clip(g, -HIDDEN_GRADIENT_CLIP, HIDDEN_GRADIENT_CLIP),)


_clip_gradient.defvjp(_clip_gradient_fwd, _clip_gradient_bwd)


def _forget_gate_bias_init(key, shape, dtype=jnp.float32):
    """Gate bias [4H] (order i, f, g, o): zero except the forget gate."""
    del key
    hidden = shape[0] // 4
    return jnp.zeros(shape, dtype).at[hidden:2 * hidden].set(FORGET_GATE_BIAS)


def _output_kernel_init(key, shape, dtype=jnp.float32):
    return jax.random.uniform(key, shape, dtype, -OUTPUT_INIT_SCALE, OUTPUT_INIT_SCALE)


class WarpLSTMCell(nn.Module):
    """An LSTM cell with fused gates (one input and one recurrent matmul for all four).

    flax's LSTMCell runs one Dense per gate and has no per-gate bias initialiser; fusing
    them is faster on CPU and lets the forget-gate bias start at DIT's value.
    """

    hidden_size: int

    @nn.compact
    def __call__(self, carry: tuple[jax.Array, jax.Array],
                 inputs: jax.Array) -> tuple[jax.Array, jax.Array]:
        """carry: (c [N, H], h [N, H]); inputs: [N, D]. Returns the new (c, h)."""
        c, h = carry
        gates = (nn.Dense(4 * self.hidden_size, use_bias=False,
                          kernel_init=nn.initializers.he_normal(), name="input")(inputs)
                 + nn.Dense(4 * self.hidden_size, kernel_init=nn.initializers.orthogonal(),
                            bias_init=_forget_gate_bias_init, name="recurrent")(h))
        i, f, g, o = jnp.split(gates, 4, axis=-1)
        c = nn.sigmoid(f) * c + nn.sigmoid(i) * jnp.tanh(g)
        h = nn.sigmoid(o) * jnp.tanh(c)
        return c, h


class WarpStep(nn.Module):
    """One LSTM step: reads the current point, applies its affine map."""

    hidden_size: int
    residual: bool

    @nn.compact
    def __call__(self, carry: tuple[jax.Array, jax.Array, jax.Array],
                 start: jax.Array) -> tuple[tuple[jax.Array, jax.Array, jax.Array], jax.Array]:
        """carry: (c [N, H], h [N, H], q [N, 3]); start: [N, 3] the input point, both in the
        internal frame. Returns the new carry and the new point q [N, 3]."""
        cell_state, hidden, q = carry
        inputs = jnp.concatenate([q, start], axis=-1) if self.residual else q
        cell_state, hidden = WarpLSTMCell(self.hidden_size, name="lstm")(
            (cell_state, hidden), inputs)
        hidden = _clip_gradient(hidden)
        scale_translation = nn.Dense(6, kernel_init=_output_kernel_init,
                                     bias_init=nn.initializers.zeros, name="affine")(hidden)
        q = (1.0 + scale_translation[:, :3]) * q + scale_translation[:, 3:]
        return (cell_state, hidden, q), q


class LSTMWarp(nn.Module):
    """DIT's LSTM warper on unit-cube points (see the module docstring)."""

    config: WarpModelConfig

    @nn.compact
    def __call__(self, points: jax.Array) -> tuple[jax.Array, jax.Array]:
        """points: [N, 3] unit-cube frame.

        Returns (warped [N, 3], intermediates [4, N, 3]): the point after every S/4 steps,
        intermediates[-1] == warped, all in the unit-cube frame.
        """
        chex.assert_rank(points, 2)
        chex.assert_axis_dimension(points, 1, 3)
        c = self.config
        start_field = {name: self.variable(PREALIGN, name, lambda v=value: jnp.asarray(v[0]))
                       .value for name, value in identity_start(c, 1).items()}
        start = 2.0 * (start_points(start_field, points) - 0.5)
        zeros = jnp.zeros((points.shape[0], c.hidden_size), points.dtype)
        # One step module scanned S times with shared parameters: a rolled loop compiles
        # in about half the time of an unrolled one.
        steps = nn.scan(WarpStep, variable_broadcast="params", split_rngs={"params": False},
                        in_axes=nn.broadcast, length=c.steps)
        _, trajectory = steps(c.hidden_size, c.residual, name="step")(
            (zeros, zeros, start), start)  # [S, N, 3]
        every = c.steps // NUM_INTERMEDIATES
        intermediates = 0.5 * trajectory[every - 1::every] + 0.5
        return intermediates[-1], intermediates


def identity_start(config: WarpModelConfig, num_warps: int) -> dict:
    """The fixed start of K warps that moves no point: {"scale": ones [K, 3]} and, with
    start_centres M, "centres" and "weights" zeros [K, M, 3], "width" ones [K]."""
    field = {"scale": np.ones((num_warps, 3), np.float32)}
    if config.start_centres:
        field.update(centres=np.zeros((num_warps, config.start_centres, 3), np.float32),
                     weights=np.zeros((num_warps, config.start_centres, 3), np.float32),
                     width=np.ones((num_warps,), np.float32))
    return field


def with_prealign(params: dict, start_field: dict) -> dict:
    """Warp params (one warp, or stacked [K, ...]) with their fixed start replaced by
    `start_field`: {"scale": [3]} and, with start_centres, "centres" [M, 3], "weights"
    [M, 3], "width" [] (each with a leading K when stacked)."""
    return {**params, PREALIGN: {k: jnp.asarray(v, jnp.float32)
                                 for k, v in start_field.items()}}


def start_points(start_field: dict, points: jax.Array) -> jax.Array:
    """The fixed start a(x) of one warp: points [N, 3] (unit cube) scaled per axis about
    the cube centre, then moved by the RBF field where there is one. Returns [N, 3]."""
    scaled = 0.5 + (points - 0.5) * start_field["scale"]
    if "centres" not in start_field:
        return scaled
    centres = start_field["centres"]
    squared = (jnp.sum(scaled ** 2, -1, keepdims=True) + jnp.sum(centres ** 2, -1)
               - 2.0 * scaled @ centres.T)  # [N, M]
    kernel = jnp.exp(-jnp.maximum(squared, 0.0) / (2.0 * start_field["width"] ** 2))
    return scaled + kernel @ start_field["weights"]


def prealigned(params: dict, points: jax.Array) -> jax.Array:
    """The start of one warp, a(x), for points [N, 3] (unit cube). Returns [N, 3]."""
    return start_points(params[PREALIGN], points)


def make_warp_model(config: WarpModelConfig) -> nn.Module:
    """The Flax warp module for `config`."""
    return LSTMWarp(config)
