"""Fitting a Shape Library's networks: what determines them (`LibraryConfig`), each
shape's key, and the vmapped fits of the shapes' SDFs, the template warps W_0j and the
plug warps W_a0, with the inputs each needs (GT samples, surface points, warp starts).
`library.py` holds the library these fill, and its persistence and queries.
"""

from __future__ import annotations

import dataclasses
import hashlib
from pathlib import Path
import time
from typing import Sequence

import jax
import jax.numpy as jnp
from jax.sharding import Mesh
import numpy as np

from shapegen_jax.library.composite import RefineConfig
from shapegen_jax.shapes.orientation import protrusion_classes
from shapegen_jax.shapes.sample_cache import training_samples
from shapegen_jax.shapes.samplers import SDFSampleConfig, sample_surface
from shapegen_jax.shapes.sources import ShapeRecord
from shapegen_jax.training import loop
from shapegen_jax.training.fit_sdf import SDFFitConfig, fit_sdfs, stack_samples
from shapegen_jax.training.fit_warp import (LOSS_TERMS, WarpFitConfig, WarpFitResult,
                                            fit_warps, near_surface, warp_start_fields)
from shapegen_jax.utils import distributed
from shapegen_jax.utils.cache import content_key


@dataclasses.dataclass(frozen=True)
class LibraryConfig:
    """Everything that determines a library's networks."""

    samples: SDFSampleConfig = SDFSampleConfig()
    sdf: SDFFitConfig = SDFFitConfig()
    warp: WarpFitConfig = WarpFitConfig()
    warp_band: float = 0.2  # warp inputs: source samples with |sdf| <= band (paper: 0.2).
    warp_surface_points: int = 50_000  # surface points per shape drawn from for L_cov.
    # With warp.coverage_pairing "normals": a surface point whose inward ray meets
    # nothing within this (unit cube) is a single sheet, and its normal is not trusted
    # (the shared mugs' walls are 0.03-0.07 thick, their cavities 0.4 and more across).
    warp_sheet_wall: float = 0.15
    refine: RefineConfig = RefineConfig()


def shape_key(seed: int, name: str) -> jax.Array:
    """A shape's key depends on the run seed and its name only, so a shape added later
    gets the key it would have had in the original build."""
    salt = int(hashlib.sha256(name.encode()).hexdigest()[:7], 16)
    return jax.random.fold_in(jax.random.PRNGKey(seed), salt)


def stack_keys(seed: int, names: Sequence[str]) -> jax.Array:
    """[K, 2]: the keys of the named shapes (`shape_key`)."""
    return jnp.stack([shape_key(seed, n) for n in names])


def _take(tree, index):
    return jax.tree_util.tree_map(lambda leaf: leaf[index], tree)


def fit_samples(records: Sequence[ShapeRecord], config: SDFSampleConfig,
                sample_cache: Path | str | None, mesh: Mesh | None) -> list:
    """The GT SDF samples of every record. For a fit over several processes, each first
    computes its share (`distributed.partition`) into the sample cache, which they share
    (one machine, or a shared filesystem), so the slow host-side work (sign computation,
    ray casts) is split; then every process reads them all back (cache hits)."""
    if mesh is not None and loop.spans_processes(mesh) and config.use_cache:
        share = distributed.partition(records)
        distributed.log(f"GT samples of {len(share)} of {len(records)} shapes: "
                        + ", ".join(r.name for r in share))
        for record in share:
            training_samples(record.mesh_unit, config, cache_dir=sample_cache)
        distributed.barrier(f"library/samples/{content_key([r.name for r in records])}")
    return [training_samples(r.mesh_unit, config, cache_dir=sample_cache) for r in records]


def fit_shape_sdfs(records: Sequence[ShapeRecord], config: LibraryConfig, seed: int,
                   checkpoint_dir: Path | None, progress: bool,
                   sample_cache: Path | str | None = None,
                   mesh: Mesh | None = None) -> tuple[dict, list[dict]]:
    """Fits the SDFs of `records` in one vmapped run. Returns stacked params, metrics
    (per shape: the fit's final loss, and its share of the fit's and the GT samples'
    seconds)."""
    began = time.perf_counter()
    samples = fit_samples(records, config.samples, sample_cache, mesh)
    seconds_samples = time.perf_counter() - began
    data = stack_samples([s.points for s in samples], [s.sdf for s in samples])
    result = fit_sdfs(data, stack_keys(seed, [r.name for r in records]), config.sdf,
                      checkpoint_dir=checkpoint_dir, progress=progress,
                      names=[r.name for r in records], mesh=mesh)
    metrics = [{"sdf_final_loss": float(result.losses[k, -1]),
                "sdf_seconds": result.seconds / len(records),
                "samples_seconds": seconds_samples / len(records)}
               for k in range(len(records))]
    return result.params, metrics


def fit_template_warps(template: ShapeRecord, targets: Sequence[ShapeRecord], target_params,
                       config: LibraryConfig, seed: int, checkpoint_dir: Path | None,
                       progress: bool, sample_cache: Path | str | None = None,
                       mesh: Mesh | None = None) -> tuple[dict, list[dict]]:
    """Fits W_0j for every target in one vmapped run. Returns stacked params, metrics."""
    samples = training_samples(template.mesh_unit, config.samples, cache_dir=sample_cache)
    points, sdf = near_surface(samples.points, samples.sdf, config.warp_band)
    names = [r.name for r in targets]
    surfaces = _surface_pair(template, targets, config)
    result = fit_warps(points, sdf, target_params, config.sdf.model,
                       stack_keys(seed, [f"{template.name}->{n}" for n in names]),
                       config.warp, **_coverage(surfaces, config),
                       start_fields=_start_fields(template, targets, surfaces, config),
                       checkpoint_dir=checkpoint_dir, progress=progress, names=names,
                       mesh=mesh)
    metrics = [dict({f"warp_final_{term}": float(result.losses[k, -1, i])
                     for i, term in enumerate(LOSS_TERMS)},
                    warp_seconds=result.seconds / len(targets)) for k in range(len(targets))]
    return result.params, metrics


def fit_plug_warps(records: Sequence[ShapeRecord], template: ShapeRecord, sdf_params,
                   config: LibraryConfig, seed: int, checkpoint_dir: Path | str | None,
                   progress: bool, sample_cache: Path | str | None,
                   mesh: Mesh | None = None) -> WarpFitResult:
    """Fits W_a0 for every record in one vmapped run, each from its own samples near its
    surface to the template's SDF (slot 0 of the stacked `sdf_params`), sharded over
    `mesh` (as in fit_shape_sdfs)."""
    near = [near_surface(s.points, s.sdf, config.warp_band)
            for s in fit_samples(records, config.samples, sample_cache, mesh)]
    size = max(len(points) for points, _ in near)
    points = np.zeros((len(near), size, 3), np.float32)
    sdf = np.zeros((len(near), size), np.float32)
    for k, (p, d) in enumerate(near):
        points[k, :len(p)], sdf[k, :len(d)] = p, d
    # Each scan's surface and the template's: for L_cov and the CPD start.
    templates = [template] * len(records)
    surfaces = _surface_pair(records, templates, config)
    return fit_warps(points, sdf, _take(sdf_params, np.zeros(len(records), int)),
                     config.sdf.model, stack_keys(seed, [r.name for r in records]),
                     config.warp, source_counts=np.array([len(p) for p, _ in near], np.int32),
                     **_coverage(surfaces, config),
                     start_fields=_start_fields(records, templates, surfaces, config),
                     checkpoint_dir=checkpoint_dir, progress=progress, mesh=mesh,
                     names=[f"{r.name}->{template.name}" for r in records])


def _extents(record: ShapeRecord) -> np.ndarray:
    """Bounding-box extents [3] of a shape in its unit cube (the largest is 1)."""
    return np.asarray(record.mesh_unit.extents, np.float64)


def _surface(record: ShapeRecord, config: LibraryConfig) -> np.ndarray:
    """Points [Ns, 3] on a shape's unit-cube surface, for L_cov and the CPD start;
    [Ns, 6] with their
    outward normals (oriented by the ground-truth SDF; zero on a single sheet) when L_cov
    pairs by normals, or with their one-hot part class (body, front, back:
    `protrusion_classes` of the canonical shape) when it pairs by parts."""
    if config.warp.coverage_pairing == "normals":
        return np.concatenate(sample_surface(record.mesh_unit, config.warp_surface_points,
                                             seed=0, orient=True,
                                             sheet_wall=config.warp_sheet_wall), axis=1)
    points = sample_surface(record.mesh_unit, config.warp_surface_points, seed=0,
                            orient=False)[0]
    if config.warp.coverage_pairing == "nearest":
        return points
    classes = protrusion_classes(record.normalization.to_metric(points))
    return np.concatenate([points, np.eye(3, dtype=points.dtype)[classes]], axis=1)


def _surface_pair(sources: ShapeRecord | Sequence[ShapeRecord],
                  targets: Sequence[ShapeRecord], config: LibraryConfig) -> dict:
    """Unit-cube surface points (`_surface`) of warps' sources (one shared source, or a
    sequence of one per target) and targets: {"source_surface": [Ns, w] or [K, Ns, w],
    "target_surface": [K, Nt, w]}, for L_cov and the CPD start; {} when the warps use
    neither."""
    if config.warp.coverage_weight <= 0 and not config.warp.model.start_centres:
        return {}
    cached = {}  # a shape appears many times as a plug's target: sample it once

    def surface(record):
        if id(record) not in cached:
            cached[id(record)] = _surface(record, config)
        return cached[id(record)]

    shared = isinstance(sources, ShapeRecord)
    return {"source_surface": (surface(sources) if shared
                               else np.stack([surface(r) for r in sources])),
            "target_surface": np.stack([surface(r) for r in targets])}


def _coverage(surfaces: dict, config: LibraryConfig) -> dict:
    """fit_warps' surface keywords for L_cov: `surfaces` when the warps use it, else {}."""
    return surfaces if config.warp.coverage_weight > 0 else {}


def _start_fields(sources: ShapeRecord | Sequence[ShapeRecord],
                  targets: Sequence[ShapeRecord], surfaces: dict,
                  config: LibraryConfig) -> dict:
    """fit_warps' start_fields for warps sources -> targets (`warp_start_fields`;
    sources as in `_surface_pair`): the bbox scaling, and CPD of the surfaces in
    `surfaces` when the model has centres."""
    source_extents = (_extents(sources) if isinstance(sources, ShapeRecord)
                      else np.stack([_extents(r) for r in sources]))
    return warp_start_fields(surfaces.get("source_surface"), surfaces.get("target_surface"),
                             source_extents,
                             np.stack([_extents(r) for r in targets]), config.warp)
