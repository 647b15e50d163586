"""The disk cache of ground-truth SDF samples, and `training_samples`, the samples an
SDF is fitted to (grid + surface set), read from it.

    grid = cached_samples(mesh_unit, kind="grid", res=256)   # computed once, then read
    data = training_samples(mesh_unit, SDFSampleConfig())   # grid + surface, cached

An entry is <root>/sdf_samples/<key>.npz (`utils.cache.ContentCache`; root is the
cache_dir argument, else $SHAPEGEN_CACHE, else ./cache). The key hashes the code
version SDF_SAMPLES_VERSION, the sampler kind, the mesh bytes and the sampler's full
parameter set (defaults filled in), so a changed input is another entry and an entry
of older sampling code is never read.
"""

from __future__ import annotations

import inspect
import logging
import math
import os
import time
from typing import Callable

import numpy as np
import trimesh

from shapegen_jax.errors import ConfigError, ShapeGenError
from shapegen_jax.shapes.samplers import (SDFSampleConfig, SDFSamples, grid_samples,
                                          surface_samples)
from shapegen_jax.utils.cache import ContentCache, content_key

log = logging.getLogger(__name__)

# Bump when sampling or sign code changes what is computed: cache entries are keyed by it.
SDF_SAMPLES_VERSION = "sdf-samples-1"
NAMESPACE = "sdf_samples"  # entries under <cache root>/sdf_samples/

# The samplers the cache can run, by kind.
SAMPLERS: dict[str, Callable[..., SDFSamples]] = {"grid": grid_samples,
                                                  "surface": surface_samples}
# Taken from the functions themselves at import, so cache keys do not change when a
# test wraps or replaces a sampler in SAMPLERS.
_SAMPLER_SIGNATURES = {kind: inspect.signature(sampler) for kind, sampler in SAMPLERS.items()}
# A fixed offset of the seed keeps the held-out set apart from the training set.
_HELD_OUT_SEED_OFFSET = 7_919


def _json_ready(value):
    if isinstance(value, dict):
        return {str(k): _json_ready(v) for k, v in sorted(value.items())}
    if isinstance(value, (list, tuple)):
        return [_json_ready(v) for v in value]
    if isinstance(value, np.ndarray):
        return _json_ready(value.tolist())
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)
    return value


def sampling_params(kind: str, **params) -> dict:
    """The full parameter set of a sampler call (defaults filled in), JSON-ready, so
    that `res=64` given or defaulted gives the same cache key."""
    if kind not in SAMPLERS:
        raise ConfigError(f"unknown sample kind '{kind}'; use " + " or ".join(SAMPLERS))
    signature = _SAMPLER_SIGNATURES[kind]
    try:
        bound = signature.bind(None, **params)
    except TypeError as error:
        raise ConfigError(f"bad parameters for {kind} samples: {error}") from None
    bound.apply_defaults()
    arguments = dict(bound.arguments)
    arguments.pop(next(iter(signature.parameters)))  # the mesh
    return _json_ready(arguments)


def _mesh_parts(mesh: trimesh.Trimesh) -> tuple[np.ndarray, np.ndarray]:
    return (np.ascontiguousarray(mesh.vertices, dtype=np.float64),
            np.ascontiguousarray(mesh.faces, dtype=np.int64))


def cache_key(mesh_unit: trimesh.Trimesh, kind: str, **params) -> str:
    """Hex key of (code version, kind, mesh bytes, full sampling parameters)."""
    return content_key(SDF_SAMPLES_VERSION, kind, *_mesh_parts(mesh_unit),
                       sampling_params(kind, **params))


def cached_samples(mesh_unit: trimesh.Trimesh, kind: str = "grid",
                   cache_dir: str | os.PathLike | None = None, **params) -> SDFSamples:
    """grid_samples or surface_samples (kind "grid" or "surface", `params` their
    keywords), read from the cache when this mesh was sampled with these parameters by
    this code version before, else computed and written (atomically) to
    <cache_dir>/sdf_samples/<key>.npz. cache_dir None: utils.cache.default_root()."""
    full_params = sampling_params(kind, **params)
    key = cache_key(mesh_unit, kind, **params)
    cache = ContentCache(cache_dir, NAMESPACE)
    path = cache.path(key, ".npz")
    if path.is_file():
        try:
            samples = SDFSamples.load(path)
            log.info("SDF samples cache hit: %s", path)
            return samples
        except ShapeGenError as error:
            log.warning("recomputing unreadable cache file: %s", error)
            path.unlink(missing_ok=True)
    computed: list[SDFSamples] = []

    def build(target) -> None:
        start = time.perf_counter()
        samples = SAMPLERS[kind](mesh_unit, **params)
        log.info("%s samples: %d points in %.1f s -> %s", kind, len(samples),
                 time.perf_counter() - start, path)
        samples.save(target, metadata={"version": SDF_SAMPLES_VERSION, "kind": kind,
                                       "mesh": content_key(*_mesh_parts(mesh_unit)),
                                       "params": full_params})
        computed.append(samples)

    path, _ = cache.file(key, ".npz", build)
    # Another process may have written the entry meanwhile; its samples are the same.
    return computed[0] if computed else SDFSamples.load(path)


def training_samples(mesh_unit: trimesh.Trimesh, config: SDFSampleConfig = SDFSampleConfig(),
                     held_out: bool = False,
                     cache_dir: str | os.PathLike | None = None) -> SDFSamples:
    """The samples an SDF is fitted to (grid + surface set), or with `held_out` an
    independent near-surface set for evaluation (no uniform share, another seed).
    Cached on disk unless config.use_cache is False: under cache_dir, else
    config.cache_dir, else utils.cache.default_root()."""
    sdf_options = {"method": config.sign_method, "hole_radius": config.hole_radius}
    root = cache_dir if cache_dir is not None else (config.cache_dir or None)

    def sample(kind: str, **params) -> SDFSamples:
        if config.use_cache:
            return cached_samples(mesh_unit, kind=kind, cache_dir=root,
                                  sdf_options=sdf_options, **params)
        return SAMPLERS[kind](mesh_unit, sdf_options=sdf_options, **params)

    if held_out:
        if config.num_held_out <= 0:
            raise ConfigError("sdf samples: num_held_out must be positive for a held-out set")
        return sample("surface", n=config.num_held_out, sigmas=config.sigmas,
                      uniform_fraction=0.0, seed=config.seed + _HELD_OUT_SEED_OFFSET,
                      lo=config.grid_lo, hi=config.grid_hi)
    parts = []
    if config.grid_resolution >= 2:
        parts.append(sample("grid", res=config.grid_resolution, lo=config.grid_lo,
                            hi=config.grid_hi, clip=config.clip))
    if config.num_surface > 0:
        parts.append(sample("surface", n=config.num_surface, sigmas=config.sigmas,
                            uniform_fraction=config.uniform_fraction, seed=config.seed,
                            lo=config.grid_lo, hi=config.grid_hi))
    return SDFSamples(np.concatenate([p.points for p in parts]),
                      np.concatenate([p.sdf for p in parts]))


__all__ = ["NAMESPACE", "SAMPLERS", "SDF_SAMPLES_VERSION", "cache_key", "cached_samples",
           "sampling_params", "training_samples"]
