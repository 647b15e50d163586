"""utils/rng.py: draws shaped for a fast compile, valued as JAX's own."""

import jax
import numpy as np

from shapegen_jax.utils import rng


def test_flat_normal_draw_is_jax_normal_bitwise():
    """utils.rng.normal draws flat (XLA:CPU compiles that 6x faster) and reshapes: the
    same values as jax.random.normal, eagerly, jitted and vmapped over keys."""
    key = jax.random.PRNGKey(3)
    for shape in [(8, 4, 10), (7,), (2, 3), (1, 16, 10)]:
        np.testing.assert_array_equal(rng.normal(key, shape), jax.random.normal(key, shape))
    keys = jax.random.split(key, 3)
    np.testing.assert_array_equal(
        jax.jit(jax.vmap(lambda k: rng.normal(k, (4, 10))))(keys),
        jax.jit(jax.vmap(lambda k: jax.random.normal(k, (4, 10))))(keys))
