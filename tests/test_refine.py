"""The refinement line search: snapping points onto an SDF's zero level set."""

import jax
import jax.numpy as jnp
import numpy as np

from shapegen_jax.geometry.refine import refine

CENTRE = jnp.array([0.5, 0.5, 0.5])
HALF_EXTENTS = jnp.array([0.2, 0.3, 0.1])


def _safe_norm(v):
    sq = jnp.sum(v ** 2, axis=-1)
    return jnp.where(sq > 0, jnp.sqrt(jnp.where(sq > 0, sq, 1.0)), 0.0)


def sphere(points, radius=0.3):
    return _safe_norm(points - CENTRE) - radius


def box(points):
    q = jnp.abs(points - CENTRE) - HALF_EXTENTS
    return _safe_norm(jnp.maximum(q, 0.0)) + jnp.minimum(jnp.max(q, axis=-1), 0.0)


def _points(n=600, seed=0):
    return jax.random.uniform(jax.random.PRNGKey(seed), (n, 3), minval=-0.05, maxval=1.05)


def test_lands_on_sphere_at_the_nearest_point():
    points = _points()
    refined, converged = jax.jit(lambda p: refine(sphere, p))(points)
    f = np.asarray(sphere(points))
    assert (f < 0).sum() > 50 and (f > 0).sum() > 50  # both sides are tested
    assert np.all(np.asarray(converged))
    np.testing.assert_allclose(np.asarray(sphere(refined)), 0.0, atol=1e-4)
    direction = (points - CENTRE) / np.linalg.norm(points - CENTRE, axis=1, keepdims=True)
    np.testing.assert_allclose(np.asarray(refined), CENTRE + 0.3 * direction, atol=1e-4)


def test_lands_on_box_at_distance_sdf():
    points = _points(seed=1)
    refined, converged = jax.jit(lambda p: refine(box, p))(points)
    assert np.all(np.asarray(converged))
    np.testing.assert_allclose(np.asarray(box(refined)), 0.0, atol=1e-4)
    # For an exact SDF the descent ray reaches the nearest surface point, |f(x)| away.
    moved = np.linalg.norm(np.asarray(refined - points), axis=1)
    np.testing.assert_allclose(moved, np.abs(np.asarray(box(points))), atol=1e-4)


def test_thin_wall_is_not_jumped_over():
    # A slab 0.01 thick, 0.3 away: a doubling line search would step across it.
    def slab(points):
        return jnp.abs(points[:, 0] - 0.8) - 0.005

    points = jnp.array([[0.5, 0.5, 0.5], [0.1, 0.2, 0.3]])
    refined, converged = refine(slab, points)
    assert np.all(np.asarray(converged))
    np.testing.assert_allclose(np.asarray(refined[:, 0]), 0.795, atol=1e-4)


def test_no_zero_crossing_is_flagged_and_finite():
    points = _points(100)
    refined, converged = refine(lambda p: 1.0 + jnp.sum(p ** 2, axis=-1), points)
    assert not np.any(np.asarray(converged))
    assert np.all(np.isfinite(np.asarray(refined)))
    # The fallback is the best point seen: never worse than the start.
    f = lambda p: 1.0 + np.sum(np.asarray(p) ** 2, axis=-1)  # noqa: E731
    assert np.all(f(refined) <= f(points) + 1e-6)


def test_centre_of_sphere_never_nan():
    centre = CENTRE[None]
    # Zero gradient (safe norm) and NaN gradient (jnp.linalg.norm at 0) alike.
    for field in (sphere, lambda p: jnp.linalg.norm(p - CENTRE, axis=-1) - 0.3):
        refined, converged = refine(field, centre)
        assert np.all(np.isfinite(np.asarray(refined)))
        assert not bool(converged[0])


def test_vmapped_over_analytic_fields_equals_separate_calls():
    radii = jnp.array([0.2, 0.35])
    points = jnp.stack([_points(200, 2), _points(200, 3)])

    def one(radius, p):
        return refine(lambda x: sphere(x, radius), p)

    refined, converged = jax.jit(jax.vmap(one))(radii, points)
    assert np.all(np.asarray(converged))
    for k in range(2):
        np.testing.assert_allclose(np.asarray(sphere(refined[k], radii[k])), 0.0, atol=1e-4)
        alone, _ = jax.jit(one)(radii[k], points[k])
        np.testing.assert_allclose(np.asarray(refined[k]), np.asarray(alone), atol=1e-6)


def test_vmapped_over_stacked_networks():
    # Two tiny tanh MLPs on top of a sphere, their parameters stacked on axis 0.
    def network(params, x):
        hidden = jnp.tanh(x @ params["w1"] + params["b1"])
        return sphere(x) + hidden @ params["w2"]

    keys = jax.random.split(jax.random.PRNGKey(4), 3)
    stacked = {"w1": jax.random.normal(keys[0], (2, 3, 16)),
               "b1": jax.random.normal(keys[1], (2, 16)),
               "w2": 0.01 * jax.random.normal(keys[2], (2, 16))}
    points = jnp.stack([_points(64, 5), _points(64, 6)])
    refined, converged = jax.jit(jax.vmap(
        lambda q, p: refine(lambda x: network(q, x), p)))(stacked, points)
    assert np.all(np.asarray(converged))
    np.testing.assert_allclose(np.asarray(jax.vmap(network)(stacked, refined)), 0.0,
                               atol=1e-4)
