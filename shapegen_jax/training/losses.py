"""Losses of warp training (paper Sec. III-B "Spatial Warping Training", after DIT).

    L = L_sdf + a_pw(t) L_pw + a_pp(t) L_pp

  L_sdf  |clamp(f_i(x)) - clamp(f_j(W(x)))|, optionally DIT's coarse-to-fine curriculum
         over the warp's intermediate outputs (`sdf_consistency_loss`);
  L_pw   Huber of the displacement |W(x) - x| (`pointwise_loss`);
  L_pp   max(|dx1 - dx2| / |x1 - x2| - eps, 0) over pairs of the batch (`point_pair_loss`).

What DIT does, and how it is ported (DIT: train_deep_implicit_templates.py, loss.py):

  * Curriculum. DIT evaluates the SDF after every quarter of the LSTM steps and averages
    four "soft L1" terms, max(|pred - gt| - e_l, 0) * (1 + lam_l sgn(gt) sgn(gt - pred)),
    with dead zones e = (2.5e-2, 1e-2, 2.5e-3, 0) and sign weights lam = (0, .1, .2, .5):
    the early steps may be off by more (coarse), the last one must match exactly (fine);
    the sign weight charges more when the warped SDF falls toward or across the surface.
  * Pointwise: Huber (delta 0.25) of the displacement, averaged over the four
    intermediates, weight 0.005 * max(1, 10 (1 - epoch / 100)): 10x at the start,
    decaying to 1x by 90 % of the first 100 of DIT's 2000 epochs.
  * Point pair: the first eighth of each shape's samples against the rest, eps = 0.5,
    a 1e-3 floor on the pair distance, summed over pairs and divided by the number of
    samples, weight 2e-5 * min(1, epoch / 100). Sum / B over B/8 x 7B/8 pairs equals
    (7B/64) x the mean over pairs; with DIT's B = 5000 samples per shape that is
    547 x mean, so DIT's weight on the MEAN over pairs is 2e-5 * 547 = 1.09e-2. Here
    the pair term is a mean (its size does not depend on the batch) over the first M
    points against the other B - M (M a config field, so memory stays M x B).
  * Schedules: the ramps are over DIT's first 100 of 2000 epochs, 5 % of the run; here
    over the first `ramp_fraction` (5 %) of the steps (`regularisation_weights`).

Units. DIT's shapes fill the unit sphere (diameter 2); ours fill the unit cube (largest
extent 1), so lengths here are c = 1/2 of DIT's. Measured in our units, for the same
warp, L_sdf and the dead zones scale by c, the Huber term by exactly c^2 (when its
delta also scales by c), and the pair ratio not at all. Keeping the total proportional
to DIT's (c x L_DIT, so the same optimum; Adam ignores the overall factor) gives:
    clamp 0.1 -> 0.05, dead zones -> (1.25e-2, 5e-3, 1.25e-3, 0), Huber delta 0.25 ->
    0.125, pair-distance floor 1e-3 -> 5e-4, a_pw 0.005 -> 0.005 / c = 0.01,
    a_pp 1.09e-2 -> c x 1.09e-2 = 5.5e-3; eps = 0.5 and the sign weights are ratios
    and stay.

Stiffer than DIT on real meshes. With DIT's eps = 0.5 and a_pp = 5.5e-3 the pair term
lets a displacement field stretch by half before it charges anything, and on real mugs
(ShapeNet, whose handles and bases differ far more than the procedural family's) the
warps used that freedom to slide surface points tangentially, where no other term sees
it: rim points 5 mm along the rim, a handle apex 2 cm up a D-shaped handle. Measured on
9 real-mug pairs (3 plugged sources x a 3-mug library; README, "Correspondence on real
meshes"), mean keypoint error at 10 cm with the old 0.25 refinement: 6.1 mm with DIT's
constants, 5.3 with eps 0.1, 5.3 with eps 0, 4.2 with eps 0.1 and a_pp x 4 (the
defaults; 4.0 with the 0.03 refinement), 4.3 with a_pp x 10.

Every norm here is a safe norm: sqrt has an infinite derivative at 0, and the
displacement of an identity warp (the initial one) is exactly 0.
"""

from __future__ import annotations

from typing import Sequence

import chex
import jax
import jax.numpy as jnp


def safe_norm(vectors: jax.Array, axis: int = -1) -> jax.Array:
    """Euclidean norm along `axis` whose gradient is 0 (not NaN) at the zero vector."""
    sq = jnp.sum(vectors ** 2, axis=axis)
    positive = sq > 0
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, sq, 1.0)), 0.0)


def sdf_consistency_loss(warped_sdf: jax.Array, source_sdf: jax.Array, clamp: float,
                         tolerances: Sequence[float] | None = None,
                         sign_weights: Sequence[float] | None = None) -> jax.Array:
    """L_sdf: clamped L1 between f_j(W_l(x)) and f_i(x), averaged over levels l.

    warped_sdf: [L, B] target SDF at the warped points of each curriculum level
      (L = 1: the final warp only; L = 4: DIT's coarse-to-fine intermediates).
    source_sdf: [B] source SDF f_i(x) at the inputs (network or ground truth).
    clamp: both sides are clipped to [-clamp, clamp] (DeepSDF/DIT).
    tolerances: [L] dead zone of each level (DIT's soft L1 eps); None = zeros.
    sign_weights: [L] DIT's lambda of each level; None = zeros (plain L1).
    Returns [].
    """
    chex.assert_rank(warped_sdf, 2)
    chex.assert_shape(source_sdf, (warped_sdf.shape[1],))
    levels = warped_sdf.shape[0]
    tolerances = jnp.zeros(levels) if tolerances is None else jnp.asarray(tolerances)
    sign_weights = jnp.zeros(levels) if sign_weights is None else jnp.asarray(sign_weights)
    chex.assert_shape([tolerances, sign_weights], (levels,))
    predicted = jnp.clip(warped_sdf, -clamp, clamp)
    target = jnp.clip(source_sdf, -clamp, clamp)[None]
    error = jnp.maximum(jnp.abs(predicted - target) - tolerances[:, None], 0.0)
    weight = 1.0 + sign_weights[:, None] * jnp.sign(target) * jnp.sign(target - predicted)
    return jnp.mean(error * weight)


def pointwise_loss(warped: jax.Array, points: jax.Array, delta: float) -> jax.Array:
    """L_pw: mean Huber of |W_l(x) - x| over levels and points.

    warped: [L, B, 3] warped points of each level (L = 1: the final warp).
    points: [B, 3] inputs x. delta: Huber threshold, unit-cube units. Returns [].
    """
    chex.assert_rank(warped, 3)
    chex.assert_shape(points, warped.shape[1:])
    displacement = warped - points[None]
    sq = jnp.sum(displacement ** 2, axis=-1)
    # The quadratic branch is written in |d|^2, so no sqrt is taken near zero at all.
    linear = delta * safe_norm(displacement) - 0.5 * delta ** 2
    return jnp.mean(jnp.where(sq < delta ** 2, 0.5 * sq, linear))


def point_pair_loss(points: jax.Array, displacement: jax.Array, num_anchors: int,
                    epsilon: float, distance_floor: float) -> jax.Array:
    """L_pp: mean of max(|d_a - d_b| / (|x_a - x_b| + floor) - eps, 0).

    The first `num_anchors` points (a) are paired with all the others (b), DIT's subset
    scheme: M x (B - M) pairs, so memory grows with M x B, not B^2.
    points: [B, 3] inputs x. displacement: [B, 3] W(x) - x.
    epsilon: allowed stretch ratio (scale-free). distance_floor: keeps the ratio finite
      for (near-)duplicate samples, unit-cube units. Returns [].
    """
    chex.assert_rank(points, 2)
    chex.assert_equal_shape([points, displacement])
    m = min(num_anchors, points.shape[0] - 1)
    anchor_points, other_points = points[:m], points[m:]
    anchor_moves, other_moves = displacement[:m], displacement[m:]
    stretch = safe_norm(anchor_moves[:, None] - other_moves[None])  # [M, B - M]
    distance = safe_norm(anchor_points[:, None] - other_points[None]) + distance_floor
    return jnp.mean(jnp.maximum(stretch / distance - epsilon, 0.0))


def coverage_loss(warped_source_surface: jax.Array, target_surface: jax.Array,
                  source_normals: jax.Array | None = None,
                  target_normals: jax.Array | None = None) -> jax.Array:
    """L_cov: mean over target surface points of the distance to the nearest warped source
    surface point, a one-sided Chamfer term (not in the paper; see `fit_warp.py`).

    L_sdf only asks that warped source points land where the target has the same SDF
    value, so a warp may fold the source surface onto part of the target and leave the
    rest uncovered (a template rim mapped onto a taller mug's wall: every term is small,
    the correspondence is off by centimetres). L_cov charges the target points no
    warped point reaches.
    warped_source_surface: [Bs, 3] W(x) of source surface points.
    target_surface: [Bt, 3] target surface points. Returns [].
    source_normals [Bs, 3], target_normals [Bt, 3] (outward unit normals, optional): a
    target point is paired only with source points whose normal (before the warp) faces
    its way, so an outer wall is not covered by the inner wall behind it; a zero normal
    (a single sheet, which faces both ways) pairs with any. A target point with no such
    partner in the batch falls back to the nearest of all. One-hot part classes in
    place of the normals (WarpFitConfig.coverage_pairing "parts") pair points of one part
    only.
    """
    chex.assert_rank([warped_source_surface, target_surface], 2)
    # Only the choice of neighbour needs all pairs, and it has no gradient: |a|^2 + |b|^2
    # - 2 a.b is one matmul, where the difference form would build a [Bt, Bs, 3] array.
    warped = jax.lax.stop_gradient(warped_source_surface)
    sq = (jnp.sum(target_surface ** 2, axis=1)[:, None] + jnp.sum(warped ** 2, axis=1)[None]
          - 2.0 * target_surface @ warped.T)
    if source_normals is not None and target_normals is not None:
        two_sided = ((jnp.sum(target_normals ** 2, axis=1) == 0.0)[:, None]
                     | (jnp.sum(source_normals ** 2, axis=1) == 0.0)[None])
        facing = ((target_normals @ source_normals.T) > 0.0) | two_sided  # [Bt, Bs]
        gated = jnp.where(facing, sq, jnp.inf)
        sq = jnp.where(jnp.any(facing, axis=1, keepdims=True), gated, sq)
    nearest = jnp.argmin(sq, axis=1)  # [Bt]; the gradient flows through the gather
    return jnp.mean(safe_norm(target_surface - warped_source_surface[nearest]))


def regularisation_weights(step: jax.Array, total_steps: int, pointwise_weight: float,
                           pointpair_weight: float,
                           ramp_fraction: float) -> tuple[jax.Array, jax.Array]:
    """DIT's schedules for (a_pw, a_pp) at `step` of `total_steps`.

    a_pw = pointwise_weight * max(1, 10 (1 - step / ramp)): strong at first, so the
      warp stays near the identity while the SDF term finds its bearings;
    a_pp = pointpair_weight * min(1, step / ramp): smoothness is phased in;
    ramp = ramp_fraction * total_steps (DIT: 100 of 2000 epochs, 0.05).
    """
    ramp = jnp.maximum(ramp_fraction * total_steps, 1.0)
    progress = jnp.asarray(step, jnp.float32) / ramp
    a_pw = pointwise_weight * jnp.maximum(1.0, 10.0 * (1.0 - progress))
    a_pp = pointpair_weight * jnp.minimum(1.0, progress)
    return a_pw, a_pp
