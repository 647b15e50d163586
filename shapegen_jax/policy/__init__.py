"""Policies that learn from generated data: the training data (dataset.py: DP3/ManiFlow
zarrs, the observation processing, DP3's sequence windows), the normaliser
(normalizer.py) and acting (inference.py). The network is models/policy.py; its
training is training/fit_policy.py."""

from shapegen_jax.policy.dataset import (Episodes, ObservationConfig, load_episodes,
                                         policy_points, read_zarr, window_indices)
from shapegen_jax.policy.inference import Policy, predict_chunks
from shapegen_jax.policy.normalizer import LinearNormalizer

__all__ = ["Episodes", "ObservationConfig", "load_episodes", "policy_points", "read_zarr",
           "window_indices", "Policy", "predict_chunks", "LinearNormalizer"]
