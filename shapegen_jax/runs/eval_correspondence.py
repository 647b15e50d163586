"""The correspondence benchmark, the run behind `experiments/eval_correspondence.py`.

    python experiments/eval_correspondence.py --categories mug,kettle

The paper shows correspondence only qualitatively (Fig. "Qualitative comparison with
feature-matching method"); this measures it, for the composite warp and for baselines
with the same signature (`baselines.py`).

Procedural test set, per category. The library is built in the run, like
`train_library.py` does: the template and `num_library_shapes` shapes with seeds
library_first_seed, library_first_seed + 1, ... (LIBRARY_SEEDS). `num_sources` held-out
shapes (HELDOUT_SEEDS from source_first_seed) play the scanned object S_a: each is
plugged once (one warp W_a0) and mapped onto every library shape S_j (the template
too, unless include_template_target is off). Per pair (S_a, S_j) every method maps
  * S_a's on-surface GT keypoints, scored against S_j's GT keypoints, and
  * `num_dense` parametric points of `sample_corresponding_points(S_a, S_j)`, scored
    against their GT partners on S_j,
with the error in mm at real size, in % of S_j's bounding-box diagonal, and in mm
rescaled to a 10 cm object (S_j's largest extent taken as 10 cm); and the share of
points that land on the right part (the part of the mesh face nearest the predicted
point vs that of the GT point).

Real kettles (`kettle_mesh_dir`, part directories): part-label transfer, both ways.
The surface samples of one kettle carry the labels of their faces; each method maps
them onto the other kettle, where the predicted label is that of the nearest face.
Balanced accuracy: the mean over the parts (body, handle, lid, spout) of the share of
a part's points that land on the same part. ShapeGen uses a 2-shape library of the two
kettles (template S_0 = kettle_names[0], S_1 the other) built with the benchmark's
library settings; for a -> b the source kettle a is plugged like a scan (its own warp
W_a0) and mapped with the composite warp W_ab, exactly as in the procedural benchmark.
So 1 -> 0 is refine(W_10(x), S_0) and 0 -> 1 is refine(W_01(refine(W_00'(x), S_0)),
S_1), where the plugged W_00' is learned, not the identity. Plugging rather than
`map_from_template` keeps both directions on the code path a real scan takes.

Methods: shapegen (composite warp with refinement), shapegen_norefine, uniform_scaling
(refined onto the library's f_j), cpd, fpfh_nn; with --paper_config also
shapegen_paper, whose library and plug warps use the paper's settings (H = 512,
S = 8, batch 8196, 2 epochs over the near-surface samples of the 256^3 grid).

Seconds: the wall time a method spends on the pairs of the procedural benchmark,
including the plug warp W_a0 for the shapegen variants (shared by shapegen and
shapegen_norefine, counted for each) and excluding the library builds, which are
offline and reported under "libraries".
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
import time
from typing import Callable, Sequence

import numpy as np

from shapegen_jax.correspondence.baselines import (CPDConfig, FPFHConfig,
                                                   PreparedShape, cpd, fpfh_nn,
                                                   library_refiner, map_in_blocks,
                                                   uniform_scaling)
from shapegen_jax.correspondence.figures import keypoint_figure
from shapegen_jax.correspondence.metrics import (REFERENCE_SIZE, PairResult,
                                                 balanced_accuracy, bbox_diagonal,
                                                 pair_ground_truth, part_correct,
                                                 per_keypoint, point_errors, summarize)
from shapegen_jax.errors import ConfigError
from shapegen_jax.library.library import (LibraryConfig, PluggedShape,
                                          ShapeLibrary)
from shapegen_jax.runs import train_library
from shapegen_jax.runs.workspace import Workspace, save_config
from shapegen_jax.shapes import procedural
from shapegen_jax.shapes.sample_cache import training_samples
from shapegen_jax.shapes.sources import (ShapeRecord, from_path,
                                         matching_seeds, procedural_records, resolve_shapes)
from shapegen_jax.training.fit_warp import near_surface
from shapegen_jax.utils.config_flags import save_json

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


@dataclasses.dataclass(frozen=True)
class CorrespondenceConfig:
    """python experiments/eval_correspondence.py --categories mug,kettle"""

    categories: tuple[str, ...] = ("mug", "kettle")  # procedural families to evaluate.
    num_library_shapes: int = 4  # library shapes besides the template.
    library_first_seed: int = 0  # library shapes use seeds library_first_seed, ... (LIBRARY_SEEDS).
    num_sources: int = 3  # held-out source shapes S_a per category, each plugged once.
    source_first_seed: int = 10000  # sources use seeds source_first_seed, ... (HELDOUT_SEEDS).
    where: tuple[str, ...] = ("kettle:handle_style=side",)  # category:params filter of its shapes.
    include_template_target: bool = True  # map onto the template S_0 as well.
    num_dense: int = 2000  # parametric GT points per pair (dense correspondence).
    methods: tuple[str, ...] = METHODS  # methods to run (shapegen_paper: see paper_config).
    kettle_mesh_dir: str = "../shared/meshes/kettle"  # real part-labelled kettles; "": skip.
    kettle_names: tuple[str, ...] = ("kettle_1", "kettle_4")  # the two kettles, template first.
    kettle_up_axis: str = "y"  # up axis of the kettle files.
    kettle_front_axis: str = "-z"  # axis of the kettle files that points to the spout.
    kettle_num_points: int = 5000  # labelled surface points per kettle for part transfer.
    library: LibraryConfig = LibraryConfig()
    cpd: CPDConfig = CPDConfig()
    fpfh: FPFHConfig = FPFHConfig()
    paper_config: bool = False  # also run shapegen_paper (the paper's warp settings).
    paper: PaperWarpConfig = PaperWarpConfig()
    figure_points: int = 3000  # grey surface samples of each shape in the figure.
    seed: int = 0  # run seed: network inits, batches, point samples.
    out_dir: str = ""  # metrics.json, config.json, figure; "": <workdir>/results/correspondence.

    def results_dir(self, workspace: Workspace) -> Path:
        return Path(self.out_dir) if self.out_dir else workspace.results("correspondence")

    def where_of(self, category: str) -> str:
        """The params filter of `category`'s procedural shapes ("" for none)."""
        for entry in self.where:
            name, sep, clause = entry.partition(":")
            if not sep:
                raise ConfigError(f"where: expected category:key=value, got '{entry}'")
            if name == category:
                return clause
        return ""

    def method_names(self) -> tuple[str, ...]:
        names = tuple(self.methods)
        if self.paper_config and PAPER_METHOD not in names:
            names += (PAPER_METHOD,)
        return names


# --quick: tiny settings for tests and smoke checks (explicit flags still win). Sources
# come from TEST_SEEDS: held-out seeds are for the benchmark only.
QUICK = {
    **{k: v for k, v in train_library.QUICK.items() if k.startswith("library.")},
    "num_library_shapes": 1,
    "num_sources": 1,
    "source_first_seed": procedural.TEST_SEEDS.start,
    "include_template_target": False,
    "num_dense": 200,
    "kettle_num_points": 600,
    "cpd.num_points": 300,
    "cpd.max_iterations": 20,
    "fpfh.num_points": 1000,
    "paper.grid_resolution": 32,
    "paper.hidden_size": 32,
    "paper.batch_size": 1024,
    "figure_points": 800,
}

# ----------------------------------------------------------------------------- methods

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
                 config: CorrespondenceConfig, paper_warp: Callable | None = None,
                 ) -> dict[str, PairMethod]:
    """Every requested method bound to the pair (S_a, S_j = library shape j).

    warp, warp_norefine, paper_warp: the shapegen maps of the pair (signature of
    `warp_method`)."""
    table = {
        "shapegen": lambda p: warp(p, shape_a, shape_b),
        "shapegen_norefine": lambda p: warp_norefine(p, shape_a, shape_b),
        "uniform_scaling": lambda p: uniform_scaling(p, shape_a, shape_b,
                                                     refine_b=library_refiner(library, j)),
        "cpd": lambda p: cpd(p, shape_a, shape_b, config.cpd),
        "fpfh_nn": lambda p: fpfh_nn(p, shape_a, shape_b, config.fpfh),
    }
    if paper_warp is not None:
        table[PAPER_METHOD] = lambda p: paper_warp(p, shape_a, shape_b)
    unknown = [n for n in names if n not in table]
    if unknown:
        raise ConfigError(f"unknown correspondence method(s) {unknown}; known: "
                          + ", ".join(list(METHODS) + [PAPER_METHOD]))
    return {n: table[n] for n in names}


# ----------------------------------------------------------------------------- libraries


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


def _build_library(records: Sequence[ShapeRecord], config: LibraryConfig, category: str,
                   seed: int, progress: bool, cache: Path | None = None
                   ) -> tuple[ShapeLibrary, dict]:
    began = time.perf_counter()
    library = ShapeLibrary.build(list(records), template=0, config=config, category=category,
                                 seed=seed, progress=progress, sample_cache=cache)
    info = {"shapes": library.names, "seconds_total": time.perf_counter() - began,
            **{k: library.timings[k] for k in ("seconds_sdf", "seconds_warps")},
            "warp_steps": config.warp.steps, "warp_hidden_size": config.warp.model.hidden_size}
    return library, info


# ----------------------------------------------------------------------------- procedural

def evaluate_category(category: str, config: CorrespondenceConfig, progress: bool = True,
                      cache: Path | None = None) -> tuple[list[PairResult], dict, dict]:
    """Builds the category's library, plugs each source and scores every method on every
    (source, library shape) pair.

    Returns (pair results, info: library timings, plug seconds and keypoint names,
    figure data of the first pair)."""
    names = config.method_names()
    where = config.where_of(category)
    library_records = resolve_shapes(category, config.num_library_shapes + 1,
                                     first_seed=config.library_first_seed, where=where)
    library, info = _build_library(library_records, config.library, category, config.seed,
                                   progress, cache)
    paper_library = None
    if PAPER_METHOD in names:
        paper_config = paper_library_config(config.library, config.paper, library.records[0],
                                            cache)
        paper_library, info["paper"] = _build_library(library_records, paper_config, category,
                                                      config.seed, progress, cache)
    sources = procedural_records(category, matching_seeds(
        category, config.num_sources, config.source_first_seed, where))
    targets = list(range(0 if config.include_template_target else 1, library.num_shapes))
    prepared = {r.name: PreparedShape(r) for r in library.records}
    results, figure, keypoint_names = [], {}, []
    info["plug_seconds"] = {}
    for index, source in enumerate(sources):
        shape_a = PreparedShape(source)
        began = time.perf_counter()
        plugged = library.plug(source, name=source.name, progress=progress,
                               sample_cache=cache)
        plug_seconds = {"shapegen": time.perf_counter() - began}
        plug_seconds["shapegen_norefine"] = plug_seconds["shapegen"]
        paper_plugged = None
        if paper_library is not None:
            began = time.perf_counter()
            paper_plugged = paper_library.plug(source, name=source.name, progress=progress,
                                               sample_cache=cache)
            plug_seconds[PAPER_METHOD] = time.perf_counter() - began
        info["plug_seconds"][source.name] = plug_seconds
        for j in targets:
            target = library.records[j]
            shape_b = prepared[target.name]
            gt = pair_ground_truth(source.procedural, target.procedural, config.num_dense,
                                   seed=config.seed + 7919 * index + j)
            keypoint_names = gt["names"]
            num_kp = len(keypoint_names)
            first_pair = index == 0 and j == targets[0]
            truth_parts = shape_b.part_labels(gt["truth"])
            methods = pair_methods(
                names, shape_a, shape_b, library, j, warp_method(plugged, j),
                warp_method(plugged, j, refine=False), config,
                paper_warp=warp_method(paper_plugged, j) if paper_plugged else None)
            for name, method in methods.items():
                began = time.perf_counter()
                predicted = method(gt["queries"])
                seconds = time.perf_counter() - began
                errors = point_errors(predicted, gt["truth"])
                ok = part_correct(shape_b.part_labels(predicted), truth_parts)
                results.append(PairResult(
                    category=category, source=source.name, target=target.name, method=name,
                    kp_err=errors[:num_kp], dense_err=errors[num_kp:], kp_part_ok=ok[:num_kp],
                    dense_part_ok=ok[num_kp:], diag=bbox_diagonal(target),
                    size=target.metric_size, seconds=seconds))
                if first_pair:
                    figure.setdefault("predicted", {})[name] = predicted[:num_kp]
            if first_pair:
                figure.update(category=category, source=shape_a, target=shape_b,
                              keypoints_a=gt["queries"][:num_kp], truth=gt["truth"][:num_kp],
                              names=keypoint_names)
            if progress:
                summary = " ".join(f"{r.method}={1000 * r.kp_err.mean():.1f}"
                                   for r in results[-len(methods):])
                print(f"[{category}] {source.name} -> {target.name}: kp mm {summary}",
                      flush=True)
    info["keypoint_names"] = keypoint_names
    return results, info, figure

# ----------------------------------------------------------------------------- real kettles


def kettle_part_transfer(config: CorrespondenceConfig, progress: bool = True,
                         cache: Path | None = None) -> dict:
    """Part-label transfer between the two real kettles, both ways (module docstring).

    Returns {"methods": {name: {"balanced_acc", "directions": {"a->b": {balanced_acc,
    per_part, seconds}}}}, "library": info}.
    """
    mesh_dir = Path(config.kettle_mesh_dir)
    if len(config.kettle_names) != 2:
        raise ConfigError(f"kettle_names: need exactly 2 kettles, got {config.kettle_names}")
    records = [from_path(mesh_dir / n, up_axis=config.kettle_up_axis,
                         front_axis=config.kettle_front_axis or None, category="kettle")
               for n in config.kettle_names]
    for r in records:
        if r.part_names is None:
            raise ConfigError(f"{r.source}: kettle part transfer needs a directory of part "
                              "meshes (body, handle, lid, spout)")
    part_names = list(records[0].part_names)
    if list(records[1].part_names) != part_names:
        raise ConfigError(f"kettles have different parts: {part_names} vs "
                          f"{list(records[1].part_names)}")
    names = config.method_names()
    library, info = _build_library(records, config.library, "kettle", config.seed, progress,
                                   cache)
    paper_library = None
    if PAPER_METHOD in names:
        paper_config = paper_library_config(config.library, config.paper, library.records[0],
                                            cache)
        paper_library, info["paper"] = _build_library(records, paper_config, "kettle",
                                                      config.seed, progress, cache)
    prepared = [PreparedShape(r) for r in library.records]

    # Each direction a -> b plugs kettle a as the scan and maps with W_ab, as the
    # procedural benchmark does.
    warps, plug_seconds = {}, {}
    for tag, lib in (("", library), ("paper", paper_library)):
        if lib is None:
            continue
        for a, b in ((0, 1), (1, 0)):
            began = time.perf_counter()
            plugged = lib.plug(lib.records[a], name=f"{lib.records[a].name}_scan",
                               progress=progress, sample_cache=cache)
            plug_seconds[tag] = plug_seconds.get(tag, 0.0) + time.perf_counter() - began
            warps.setdefault(tag, {})[(a, b)] = (warp_method(plugged, b),
                                                 warp_method(plugged, b, refine=False))
    info["plug_seconds"] = plug_seconds

    out: dict = {name: {"directions": {}} for name in names}
    transfer_figure = {}
    for a, b in ((0, 1), (1, 0)):
        shape_a, shape_b = prepared[a], prepared[b]
        points_unit, _ = shape_a.surface_samples(config.kettle_num_points, config.seed + a)
        points = shape_a.record.normalization.to_metric(points_unit)
        truth = shape_a.part_labels(points)
        refined, unrefined = warps[""][(a, b)]
        methods = pair_methods(names, shape_a, shape_b, library, b, refined, unrefined, config,
                               paper_warp=warps["paper"][(a, b)][0] if "paper" in warps else None)
        for name, method in methods.items():
            began = time.perf_counter()
            predicted = method(points)
            seconds = time.perf_counter() - began
            labels = shape_b.part_labels(predicted)
            acc, per_part = balanced_accuracy(labels, truth, labels=range(len(part_names)))
            key = f"{shape_a.name}->{shape_b.name}"
            out[name]["directions"][key] = {
                "balanced_acc": acc, "per_part": {part_names[k]: v for k, v in per_part.items()},
                "accuracy": float(np.mean(labels == truth)), "seconds": seconds}
            if a == 0:
                transfer_figure[name] = (predicted, labels)
            if progress:
                print(f"[kettle parts] {key} {name}: balanced acc {100 * acc:.1f}%", flush=True)
        if a == 0:
            transfer_figure["_truth"] = (points, truth)
    plug_of = {"shapegen": "", "shapegen_norefine": "", PAPER_METHOD: "paper"}
    for name in names:
        directions = out[name]["directions"].values()
        out[name]["balanced_acc"] = float(np.mean([d["balanced_acc"] for d in directions]))
        # The shapegen variants need the plug warps.
        out[name]["seconds"] = (float(sum(d["seconds"] for d in directions))
                                + plug_seconds.get(plug_of.get(name), 0.0))
    info["part_names"] = part_names
    return {"methods": out, "library": info, "figure": transfer_figure,
            "shapes": prepared}

# ----------------------------------------------------------------------------- the run


def format_table(metrics: dict) -> str:
    """The printed table: one row per method."""
    header = (f"{'method':<18} {'kp mm':>7} {'kp %diag':>8} {'kp@10cm':>8} {'dense mm':>9} "
              f"{'part %':>7} {'kettle %':>9} {'seconds':>8}")
    lines = [header, "-" * len(header)]

    def fmt(value, scale=1.0, width=7, digits=2):
        return f"{'-':>{width}}" if value is None else f"{scale * value:>{width}.{digits}f}"

    for name, m in metrics["methods"].items():
        lines.append(f"{name:<18} {fmt(m.get('kp_err_mm_mean'))} "
                     f"{fmt(m.get('kp_err_pct_mean'), width=8)} "
                     f"{fmt(m.get('kp_err_mm_10cm_mean'), width=8)} "
                     f"{fmt(m.get('dense_err_mm_mean'), width=9)} "
                     f"{fmt(m.get('part_correct_rate'), 100.0, digits=1)} "
                     f"{fmt(m.get('kettle_part_transfer_acc'), 100.0, width=9, digits=1)} "
                     f"{fmt(m.get('seconds'), width=8, digits=1)}")
    return "\n".join(lines)


def run(config: CorrespondenceConfig, workspace: Workspace = Workspace(),
        progress: bool = True) -> dict:
    """Runs the benchmark; writes metrics.json, config.json and correspondence.png."""
    out_dir = config.results_dir(workspace)
    out_dir.mkdir(parents=True, exist_ok=True)
    save_config(config, workspace, out_dir)
    for category in config.categories:
        procedural.family(category)  # unknown categories fail before any work
    names = config.method_names()
    began = time.perf_counter()
    results, libraries, figures, keypoint_names = [], {}, [], {}
    for category in config.categories:
        category_results, info, figure = evaluate_category(category, config, progress,
                                                                 workspace.cache())
        results += category_results
        keypoint_names[category] = info.pop("keypoint_names")
        libraries[category] = info
        if figure:
            figures.append(figure)
    kettle = None
    if config.kettle_mesh_dir:
        if not Path(config.kettle_mesh_dir).is_dir():
            raise ConfigError(f"{config.kettle_mesh_dir}: kettle mesh directory does not "
                              "exist (pass --kettle_mesh_dir='' to skip the real kettles)")
        kettle = kettle_part_transfer(config, progress, workspace.cache())
        libraries["kettle_real"] = kettle["library"]

    def plug_seconds(name: str, category: str) -> float:
        # Plugging S_a is part of what a shapegen method costs on its pairs.
        return sum(p.get(name, 0.0) for p in libraries[category]["plug_seconds"].values())

    methods = {}
    for name in names:
        mine = [r for r in results if r.method == name]
        entry = summarize(mine, sum(plug_seconds(name, c) for c in config.categories))
        entry["kettle_part_transfer_acc"] = (kettle["methods"][name]["balanced_acc"]
                                             if kettle else None)
        entry["per_category"] = {
            c: summarize([r for r in mine if r.category == c], plug_seconds(name, c))
            for c in config.categories}
        entry["per_keypoint"] = {
            c: per_keypoint([r for r in mine if r.category == c], keypoint_names[c])
            for c in config.categories}
        if kettle:
            entry["kettle_real"] = kettle["methods"][name]
        methods[name] = entry
    pairs = [{"category": r.category, "source": r.source, "target": r.target,
              "method": r.method, "kp_err_mm_mean": 1000.0 * float(r.kp_err.mean()),
              "dense_err_mm_mean": 1000.0 * float(r.dense_err.mean()),
              "part_correct_rate": float(r.kp_part_ok.mean()), "seconds": r.seconds}
             for r in results]
    figure = keypoint_figure(figures, kettle, config.figure_points,
                             out_dir / "correspondence.png", seed=config.seed)
    metrics = {
        "methods": methods,
        "categories": list(config.categories),
        "reference_size_m": REFERENCE_SIZE,
        "libraries": libraries,
        "pairs": pairs,
        "figure": figure.name,
        "seconds_total": time.perf_counter() - began,
    }
    save_json(metrics, out_dir / "metrics.json")
    return metrics
