"""The Shape Library: stacked SDFs and template warps, plug-in and composite warps."""

from shapegen_jax.library.composite import RefineConfig
from shapegen_jax.library.fitting import LibraryConfig
from shapegen_jax.library.library import PluggedShape, ShapeLibrary

__all__ = ["LibraryConfig", "PluggedShape", "RefineConfig", "ShapeLibrary"]
