"""Procedural shape families: parametric mugs and kettles sampled by seed.

Each shape is a `ProceduralShape`: a watertight mesh in metres in the canonical object
frame (z up, base on z = 0, centred on the body axis; mug handle toward +x, kettle spout
toward +x and handle toward -x), per-face part labels, ground-truth keypoints, task
metadata, the analytic SDF it was meshed from, and ground-truth dense correspondence
through parametric (part, u, v) surface coordinates.

    from shapegen_jax.shapes import procedural
    mug = procedural.make_shape("mug", 1234)
    pa, pb, part, uv = procedural.sample_corresponding_points(mug, other_mug, 500, seed=0)

Seed ranges. A shape is a pure function of (category, seed), so keeping the ranges
apart keeps evaluation honest:
  LIBRARY_SEEDS  shapes that may go into Shape Libraries, defaults and source demos.
  TEST_SEEDS     shapes for pytest and quick checks.
  HELDOUT_SEEDS  held-out evaluation objects; never used for libraries, demos or tests.
"""

from __future__ import annotations

from types import ModuleType

from shapegen_jax.errors import ConfigError
from shapegen_jax.shapes.procedural import kettle, mug
from shapegen_jax.shapes.procedural.base import (
    ProceduralShape,
    sample_corresponding_points,
)

CATEGORIES = ("mug", "kettle")
LIBRARY_SEEDS = range(0, 1000)          # Shape Libraries, defaults, source demos
TEST_SEEDS = range(1000, 2000)          # pytest and quick checks
HELDOUT_SEEDS = range(10000, 20000)     # held-out evaluation objects only

_FAMILIES = {"mug": mug, "kettle": kettle}


def family(category: str) -> ModuleType:
    """The family module of a category (sample_params, build, make, PART_NAMES,
    KEYPOINT_NAMES, ON_SURFACE_KEYPOINTS)."""
    if category not in _FAMILIES:
        raise ConfigError(f"unknown category '{category}'; known: " + ", ".join(CATEGORIES))
    return _FAMILIES[category]


def sample_params(category: str, seed: int) -> dict:
    """The params dict that (category, seed) stands for."""
    return family(category).sample_params(seed)


def make_shape(category: str, seed: int) -> ProceduralShape:
    """The shape of (category, seed); the same seed always gives the same shape."""
    return family(category).make(seed)


__all__ = [
    "CATEGORIES", "LIBRARY_SEEDS", "TEST_SEEDS", "HELDOUT_SEEDS", "ProceduralShape",
    "family", "make_shape", "sample_params", "sample_corresponding_points",
]
