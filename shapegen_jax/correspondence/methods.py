"""The correspondence methods the benchmark compares, bound to one pair of shapes
(runs/eval_correspondence.py): the composite warp W_aj with and without refinement,
the baselines of `baselines.py`, and the paper's warp settings (shapegen_paper)."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
import time
from typing import Callable, Sequence

import numpy as np

from shapegen_jax.correspondence.baselines import (BASELINE_REFINE, CPDConfig, FPFHConfig,
                                                   PreparedShape, cpd, fpfh_nn,
                                                   library_refiner, map_in_blocks,
                                                   uniform_scaling)
from shapegen_jax.errors import ConfigError
from shapegen_jax.library import LibraryConfig, PluggedShape, ShapeLibrary
from shapegen_jax.shapes.sample_cache import training_samples
from shapegen_jax.shapes.sources import ShapeRecord
from shapegen_jax.training.fit_warp import near_surface

METHODS = ("shapegen", "shapegen_norefine", "uniform_scaling", "cpd", "fpfh_nn")
PAPER_METHOD = "shapegen_paper"


@dataclasses.dataclass(frozen=True)
class PaperWarpConfig:
    """The paper's warp training (appendix "Warping Training"), used with --paper_config."""

    hidden_size: int = 512  # LSTM hidden size H (paper/DIT: 512).
    lstm_steps: int = 8  # LSTM steps S (paper/DIT: 8).
    batch_size: int = 8196  # samples per warp per step (paper: 8196).
    epochs: float = 2.0  # passes over the template's near-surface grid samples (paper: 2).
    grid_resolution: int = 256  # warp (and SDF) inputs: this grid only, no surface set.


# A method bound to one pair: points_a [N, 3] metres -> points on S_j [N, 3] metres.
PairMethod = Callable[[np.ndarray], np.ndarray]


def warp_method(plugged: PluggedShape, j: int, refine: bool = True) -> Callable:
    """The composite warp W_aj with the baselines' signature (shape_a must be the
    plugged shape, shape_b library shape j)."""

    def method(points_a, shape_a=None, shape_b=None):
        del shape_a, shape_b  # the warp already knows both
        return map_in_blocks(lambda p: plugged.map_points(p, j, refine=refine), points_a)

    return method


def pair_methods(names: Sequence[str], shape_a: PreparedShape, shape_b: PreparedShape,
                 library: ShapeLibrary, j: int, warp: Callable, warp_norefine: Callable,
                 cpd_config: CPDConfig, fpfh_config: FPFHConfig,
                 paper_warp: Callable | None = None) -> dict[str, PairMethod]:
    """Every requested method bound to the pair (S_a, S_j = library shape j).

    warp, warp_norefine, paper_warp: the shapegen maps of the pair (signature of
    `warp_method`)."""
    table = {
        "shapegen": lambda p: warp(p, shape_a, shape_b),
        "shapegen_norefine": lambda p: warp_norefine(p, shape_a, shape_b),
        "uniform_scaling": lambda p: uniform_scaling(
            p, shape_a, shape_b, refine_b=library_refiner(library, j, BASELINE_REFINE)),
        "cpd": lambda p: cpd(p, shape_a, shape_b, cpd_config),
        "fpfh_nn": lambda p: fpfh_nn(p, shape_a, shape_b, fpfh_config),
    }
    if paper_warp is not None:
        table[PAPER_METHOD] = lambda p: paper_warp(p, shape_a, shape_b)
    unknown = [n for n in names if n not in table]
    if unknown:
        raise ConfigError(f"unknown correspondence method(s) {unknown}; known: "
                          + ", ".join(list(METHODS) + [PAPER_METHOD]))
    return {n: table[n] for n in names}



def paper_library_config(base: LibraryConfig, paper: PaperWarpConfig,
                         template: ShapeRecord, sample_cache: Path | None = None) -> LibraryConfig:
    """The library config of the paper's warps: grid-only samples at the paper's
    resolution, H and S of DIT, batch 8196 and as many steps as `epochs` passes over
    the template's near-surface samples take (plug warps reuse that step count: their
    sources have about as many samples)."""
    samples = dataclasses.replace(base.samples, grid_resolution=paper.grid_resolution,
                                  num_surface=0)
    data = training_samples(template.mesh_unit, samples, cache_dir=sample_cache)
    points, _ = near_surface(data.points, data.sdf, base.warp_band)
    steps = max(1, math.ceil(paper.epochs * len(points) / paper.batch_size))
    model = dataclasses.replace(base.warp.model, hidden_size=paper.hidden_size,
                                steps=paper.lstm_steps)
    warp = dataclasses.replace(base.warp, model=model, batch_size=paper.batch_size,
                               steps=steps, steps_per_call=min(base.warp.steps_per_call, steps))
    return dataclasses.replace(base, samples=samples, warp=warp)


def build_library(records: Sequence[ShapeRecord], config: LibraryConfig, category: str,
                   seed: int, progress: bool, cache: Path | None = None
                   ) -> tuple[ShapeLibrary, dict]:
    """ShapeLibrary.build of `records` (template first), and its timings for metrics."""
    began = time.perf_counter()
    library = ShapeLibrary.build(list(records), template=0, config=config, category=category,
                                 seed=seed, progress=progress, sample_cache=cache)
    info = {"shapes": library.names, "seconds_total": time.perf_counter() - began,
            **{k: library.timings[k] for k in ("seconds_sdf", "seconds_warps")},
            "warp_steps": config.warp.steps, "warp_hidden_size": config.warp.model.hidden_size}
    return library, info


@dataclasses.dataclass(frozen=True)
class MethodSetup:
    """What every benchmark section needs to run the methods: their names, the library
    settings (and the paper's), the baselines' settings and the run seed."""

    names: tuple[str, ...]
    library: LibraryConfig
    cpd: CPDConfig
    fpfh: FPFHConfig
    paper: PaperWarpConfig
    seed: int
