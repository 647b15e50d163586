"""Snapping points onto an SDF's zero level set (paper appendix "Warping Refinement").

    refine(x, S) = x - t* sgn(f(x)) grad f(x),   t* = min{t > 0 : f(x - t sgn(f) grad f) = 0}

The paper solves this with a line search along the gradient. Here the direction is the
unit vector d = -sgn(f(x)) grad f / |grad f| (so t is a distance), and t* is found in
two bounded phases, vectorised over points and jit-compilable:

  1. march: steps of max(|f|, min_step) along the ray (sphere tracing: an SDF is
     1-Lipschitz, so a step of |f| cannot jump over a surface; doubling steps would
     jump over thin walls such as a mug's), until f(x + t d) leaves the sign of f(x).
     That brackets the first crossing between the last two positions. For an exact
     SDF the first step, t = |f(x)|, already lands on the nearest surface point;
  2. bisection: a fixed number of halvings of the bracket.

A point whose ray does not cross the surface within the step budget and max_distance
(a flat or zero gradient, a field without a zero level, a ray that leaves the shape's
domain) keeps the best point seen on its ray (smallest |f|) and is flagged
converged = False. Nothing is NaN: the
gradient is normalised safely and non-finite gradients count as zero.

    refined, converged = refine(lambda p: model.apply(params, p), points)
    # many shapes at once: vmap over stacked params and [K, N, 3] points
    jax.vmap(lambda q, p: refine(lambda x: model.apply(q, x), p))(stacked, points)
"""

from __future__ import annotations

from typing import Callable

import chex
import jax
import jax.numpy as jnp

from shapegen_jax.errors import ConfigError

SDFFunction = Callable[[jax.Array], jax.Array]


def _safe_unit(vectors: jax.Array) -> jax.Array:
    """[N, 3] -> unit vectors [N, 3]; zero (or non-finite) rows map to zero."""
    vectors = jnp.where(jnp.isfinite(vectors), vectors, 0.0)
    sq = jnp.sum(vectors ** 2, axis=-1, keepdims=True)
    positive = sq > 0
    return jnp.where(positive, vectors / jnp.sqrt(jnp.where(positive, sq, 1.0)), 0.0)


def refine(sdf_fn: SDFFunction, points: jax.Array, min_step: float = 1e-3,
           max_distance: float = 1.0, num_march_steps: int = 32,
           num_bisections: int = 20) -> tuple[jax.Array, jax.Array]:
    """Moves each point to the first zero crossing of f along its descent direction.

    sdf_fn: f, [N, 3] -> [N], a pointwise function (row n of the output depends on row n
      of the input only, so the gradient is one vector-Jacobian product).
    points: [N, 3].
    min_step: the smallest march step (units of the points: unit-cube units for library
      SDFs); it keeps the march moving where |f| is tiny but has not changed sign.
    max_distance: no point moves farther (no surface in the unit cube is farther than ~1).
    num_march_steps: bound on the march steps (phase 1).
    num_bisections: halvings of the bracket; the final error along the ray is at most
      (bracket length) / 2^(num_bisections + 1).
    Returns refined [N, 3] and converged [N] bool (a sign change was found, or f(x) = 0).
    """
    chex.assert_rank(points, 2)
    if not 0 < min_step <= max_distance:
        raise ConfigError(f"refine: need 0 < min_step <= max_distance, got {min_step}, "
                         f"{max_distance}")
    # f is pointwise, so the vector-Jacobian product with ones is the per-point gradient.
    f0, pullback = jax.vjp(sdf_fn, points)
    (gradient,) = pullback(jnp.ones_like(f0))
    start_sign = jnp.sign(f0)
    direction = -start_sign[:, None] * _safe_unit(gradient)
    on_surface = f0 == 0

    def f_at(t):
        return sdf_fn(points + t[:, None] * direction)

    def crossed(f):
        return jnp.sign(f) != start_sign

    # Phase 1: march. A step of |f| cannot jump over a surface of a true SDF (it is
    # 1-Lipschitz), so thin walls are not skipped; doubling steps would skip them.
    def march(_, state):
        found, t, f, lo, hi, best_t, best_abs = state
        step = jnp.maximum(jnp.abs(f), min_step)
        t_next = jnp.minimum(t + step, max_distance)
        f_next = f_at(t_next)
        newly = ~found & crossed(f_next)
        lo = jnp.where(newly, t, lo)
        hi = jnp.where(newly, t_next, hi)
        better = ~found & (jnp.abs(f_next) < best_abs)
        best_t = jnp.where(better, t_next, best_t)
        best_abs = jnp.where(better, jnp.abs(f_next), best_abs)
        moving = ~(found | newly)
        t = jnp.where(moving, t_next, t)
        f = jnp.where(moving, f_next, f)
        return found | newly, t, f, lo, hi, best_t, best_abs

    zeros = jnp.zeros_like(f0)
    init = (on_surface, zeros, f0, zeros, zeros, zeros, jnp.abs(f0))
    found, _, _, lo, hi, best_t, _ = jax.lax.fori_loop(0, num_march_steps, march, init)

    # Phase 2: bisection of [lo, hi], keeping lo on the starting side.
    def bisect(_, bracket):
        lo, hi = bracket
        mid = 0.5 * (lo + hi)
        to_hi = crossed(f_at(mid))
        return jnp.where(to_hi, lo, mid), jnp.where(to_hi, mid, hi)

    lo, hi = jax.lax.fori_loop(0, num_bisections, bisect, (lo, hi))
    t_star = jnp.where(on_surface, 0.0, jnp.where(found, 0.5 * (lo + hi), best_t))
    return points + t_star[:, None] * direction, found
