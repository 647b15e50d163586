"""Action chunks from a trained flow policy: Euler integration of its velocity field from
noise (t = 0) to data (t = 1), on the EMA weights, then un-normalised.

    chunk = predict_chunks(policy, points [B, To, N, 3], state [B, To, S], key)  # [B, Tp, A]

With dt = 1 / steps, each step is x <- x + dt v(x, t, dt): the consistency training
makes 1-2 steps usable (ManiFlow); 10 is the released configs' choice (a flag).

The start x0 is noise scaled by `inference_noise` (1: the N(0, I) the policy trained
from). At 0 every chunk starts at the noise's mean, so the chunk is a deterministic
function of the observation. Measured on a table policy's training frames: the chunks
from 16 noise draws spread by 4.5 mm on average around their mean (1.7-14 mm by the 8th
executed row), more than the 2 mm the world's contact rules allow (README, "Policies").

Rotation columns come out of the network unconstrained; `rows_to_poses`
(generation/writer.py) re-orthonormalises them (Gram-Schmidt) before a pose is used.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp

from shapegen_jax.models.policy import FlowPolicy, PolicyModelConfig
from shapegen_jax.policy.dataset import relative_anchor
from shapegen_jax.policy.normalizer import LinearNormalizer
from shapegen_jax.training.fit_policy import apply_batch
from shapegen_jax.utils import rng


@dataclasses.dataclass(frozen=True, eq=False)
class Policy:
    """A trained policy, ready to act.

    Attributes:
      model: the network's config.
      params: the EMA weights of ONE policy (not the {"online", "ema"} pair).
      state_normalizer, action_normalizer: fitted on its training data.
      obs_horizon, horizon, n_action_steps: To, Tp and the actions executed per chunk.
      num_points: N_pol the observation must have.
      inference_steps: Euler steps per chunk.
      inference_noise: the scale of the starting noise x0 (1: as trained; 0: x0 = 0).
      action_frame: "absolute", or "relative": chunks are offsets from the state of
        the current (last observed) frame (policy/dataset.py).
    """

    model: PolicyModelConfig
    params: dict
    state_normalizer: LinearNormalizer
    action_normalizer: LinearNormalizer
    obs_horizon: int
    horizon: int
    n_action_steps: int
    num_points: int
    inference_steps: int = 2
    action_frame: str = "absolute"
    inference_noise: float = 1.0


@functools.lru_cache(maxsize=8)
def _sampler(model: PolicyModelConfig, steps: int):
    network = FlowPolicy(model)

    def sample(params, noise, points, state):
        dt = 1.0 / steps
        batch = noise.shape[0]

        def step(x, i):
            t = jnp.full((batch,), i * dt, jnp.float32)
            v = apply_batch(network, params, x, t, jnp.full((batch,), dt, jnp.float32),
                            points, state)
            return x + dt * v, None

        x, _ = jax.lax.scan(step, noise, jnp.arange(steps, dtype=jnp.float32))
        return x

    return jax.jit(sample)


def predict_chunks(policy: Policy, points, state, key) -> jnp.ndarray:
    """points [B, To, N, 3], state [B, To, S] (raw) -> actions [B, Tp, A] (raw units,
    absolute whatever the policy's action frame)."""
    noise = policy.inference_noise * rng.normal(
        key, (points.shape[0], policy.horizon, policy.model.action_dim))
    normalized = policy.state_normalizer.normalize(jnp.asarray(state, jnp.float32))
    x = _sampler(policy.model, policy.inference_steps)(
        policy.params, noise, jnp.asarray(points, jnp.float32), normalized)
    actions = policy.action_normalizer.unnormalize(x)
    if policy.action_frame == "relative":
        actions = actions + relative_anchor(jnp.asarray(state, jnp.float32)[:, -1:, :])
    return actions
