"""The composite warp of the paper, W_aj = refine(W_0j(refine(W_a0(x), S_0)), S_j), in jnp.

All functions take ONE shape's parameters and are vmapped by the caller over j; points
are in unit-cube frames: x in S_a's, the intermediate in the template's, the result in
S_j's.
"""

from __future__ import annotations

import dataclasses
from typing import Callable

import jax
import jax.numpy as jnp

from shapegen_jax.geometry.refine import refine
from shapegen_jax.models.sdf import SDFModelConfig, make_sdf_model
from shapegen_jax.models.warp import WarpModelConfig, make_warp_model


@dataclasses.dataclass(frozen=True)
class RefineConfig:
    """The refinement line search (appendix "Warping Refinement"), unit-cube units.

    max_distance bounds how far a point may move: a warp lands within millimetres of
    the surface, and on real mugs with thick bottoms and handle roots a search of up to
    0.25 (the old default) let the first crossing be another sheet's: measured on 9
    real-mug pairs, mean keypoint error 5.25 mm with 0.25, 4.50 mm with 0.03, 4.40 mm
    with no refinement (README, "Correspondence on real meshes")."""

    enabled: bool = True  # refine after each warp (off: the shapegen_norefine ablation).
    min_step: float = 1e-3  # smallest march step.
    max_distance: float = 0.03  # no point moves farther (a longer search jumps thin walls).
    march_steps: int = 32  # bound on the march steps before bisection.
    bisections: int = 20  # halvings of the bracket once a sign change is found.


def make_refiner(sdf_model: SDFModelConfig, config: RefineConfig) -> Callable:
    """refine_on(sdf_params, points [N, 3]) -> (points [N, 3], converged [N])."""
    apply = make_sdf_model(sdf_model).apply

    def refine_on(sdf_params, points):
        if not config.enabled:
            return points, jnp.ones(points.shape[:1], bool)
        return refine(lambda p: apply(sdf_params, p), points, min_step=config.min_step,
                      max_distance=config.max_distance, num_march_steps=config.march_steps,
                      num_bisections=config.bisections)

    return refine_on


def make_composite_warp(warp_model: WarpModelConfig, sdf_model: SDFModelConfig,
                        config: RefineConfig) -> Callable:
    """composite(plug_params, template_sdf, warp_j, sdf_j, is_template_j, x [N, 3])
    -> (y [N, 3], converged [N]).

    plug_params: W_a0 (scan -> template); template_sdf: f_0; warp_j, sdf_j: W_0j and f_j;
    is_template_j: bool, j is the template itself (W_00 is the identity, not a network).
    """
    warp = make_warp_model(warp_model)
    refine_on = make_refiner(sdf_model, config)

    def composite(plug_params, template_sdf, warp_j, sdf_j, is_template_j, x):
        on_template, ok_0 = refine_on(template_sdf, warp.apply(plug_params, x)[0])
        y = jnp.where(is_template_j, on_template, warp.apply(warp_j, on_template)[0])
        y, ok_j = refine_on(sdf_j, y)
        return y, ok_0 & ok_j

    return composite


def make_template_warp(warp_model: WarpModelConfig, sdf_model: SDFModelConfig,
                       config: RefineConfig) -> Callable:
    """from_template(warp_j, sdf_j, is_template_j, x0 [N, 3]) -> (y [N, 3], converged [N]):
    refine(W_0j(x0), S_j), points of the template to shape j."""
    warp = make_warp_model(warp_model)
    refine_on = make_refiner(sdf_model, config)

    def from_template(warp_j, sdf_j, is_template_j, x0):
        y = jnp.where(is_template_j, x0, warp.apply(warp_j, x0)[0])
        return refine_on(sdf_j, y)

    return from_template


def to_unit(points: jax.Array, scale: jax.Array, offset: jax.Array) -> jax.Array:
    """Metres -> unit cube, u = scale * x + offset. points [N, 3], scale [], offset [3]."""
    return scale * points + offset


def to_metric(points: jax.Array, scale: jax.Array, offset: jax.Array) -> jax.Array:
    """Unit cube -> metres. points [N, 3], scale [], offset [3]."""
    return (points - offset) / scale
