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


def test_beta_one_has_the_beta_distribution():
    """Beta(1, b) by the inverse CDF: in [0, 1), its moments and its CDF are Beta(1, b)'s
    (Kolmogorov-Smirnov distance against the closed form, far below what a wrong b gives)."""
    for b in (1.0, 1.5, 3.0):
        draws = np.asarray(rng.beta_one(jax.random.PRNGKey(0), b, (200, 100))).ravel()
        assert draws.shape == (20000,) and draws.min() >= 0 and draws.max() < 1
        np.testing.assert_allclose(draws.mean(), 1 / (1 + b), atol=0.01)
        np.testing.assert_allclose(draws.var(), b / ((1 + b) ** 2 * (2 + b)), rtol=0.05)
        x = np.sort(draws)
        empirical = np.arange(1, len(x) + 1) / len(x)
        assert np.abs(empirical - (1 - (1 - x) ** b)).max() < 0.015
        assert np.abs(empirical - (1 - (1 - x) ** (1.2 * b))).max() > 0.03
    assert rng.beta_one(jax.random.PRNGKey(1), 1.5, (2, 3)).shape == (2, 3)
