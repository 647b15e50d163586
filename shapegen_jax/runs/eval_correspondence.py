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

Real meshes (`runs/correspondence_real.py`, flags --real_*): keypoint transfer between
the 14 real mugs of ../shared/meshes (a library of some, the others plugged like scans)
with geometric ground truth, and part-label transfer between the two part-labelled
real kettles, both ways; under "real" in metrics.json.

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
from pathlib import Path
import time

from shapegen_jax.correspondence.baselines import CPDConfig, FPFHConfig, PreparedShape
from shapegen_jax.correspondence.figures import keypoint_figure
from shapegen_jax.correspondence.methods import (METHODS, PAPER_METHOD, MethodSetup,
                                                 PaperWarpConfig, build_library, pair_methods,
                                                 paper_library_config, warp_method)
from shapegen_jax.correspondence.metrics import (REFERENCE_SIZE, PairResult, bbox_diagonal,
                                                 pair_ground_truth, part_correct,
                                                 per_keypoint, point_errors, summarize)
from shapegen_jax.errors import ConfigError
from shapegen_jax.library import LibraryConfig
from shapegen_jax.runs import train_library
from shapegen_jax.runs.correspondence_real import RealConfig, evaluate_real
from shapegen_jax.runs.workspace import Workspace, save_config
from shapegen_jax.shapes import procedural
from shapegen_jax.shapes.sources import matching_seeds, procedural_records, resolve_shapes
from shapegen_jax.utils.config_flags import save_json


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
    real: RealConfig = RealConfig()  # the real-mesh benchmark (mugs, kettles).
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
    "real.kettle_num_points": 600,
    "real.mug_library": ("mimicgen_34ae0b61", "mimicgen_8012f52d"),
    "real.mug_max_sources": 1,
    "cpd.num_points": 300,
    "cpd.max_iterations": 20,
    "fpfh.num_points": 1000,
    "paper.grid_resolution": 32,
    "paper.hidden_size": 32,
    "paper.batch_size": 1024,
    "figure_points": 800,
}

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
    library, info = build_library(library_records, config.library, category, config.seed,
                                   progress, cache)
    paper_library = None
    if PAPER_METHOD in names:
        paper_config = paper_library_config(config.library, config.paper, library.records[0],
                                            cache)
        paper_library, info["paper"] = build_library(library_records, paper_config, category,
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
                warp_method(plugged, j, refine=False), config.cpd, config.fpfh,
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
    real = metrics.get("real", {}).get("methods", {})
    keypoints = next((list(m["mug_per_keypoint"]) for m in real.values()
                      if "mug_per_keypoint" in m), [])
    if real:
        header = (f"{'real meshes':<18} {'mug mm':>7} " + " ".join(f"{k[:9]:>9}" for k in keypoints)
                  + f" {'kettle %':>9} {'shared %':>9}")
        lines += ["", header, "-" * len(header)]
        for name, m in real.items():
            per = m.get("mug_per_keypoint", {})
            lines.append(f"{name:<18} {fmt(m.get('mug_kp_err_mm_10cm_mean'))} "
                         + " ".join(fmt(per.get(k), width=9) for k in keypoints)
                         + f" {fmt(m.get('kettle_balanced_acc'), 100.0, width=9, digits=1)}"
                         + f" {fmt(m.get('kettle_balanced_acc_shared'), 100.0, width=9, digits=1)}")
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
    setup = MethodSetup(names=names, library=config.library, cpd=config.cpd,
                        fpfh=config.fpfh, paper=config.paper, seed=config.seed)
    real = evaluate_real(config.real, setup, progress, workspace.cache())
    kettle = real.pop("_kettle")
    if "_mug_figure" in real:
        figures.append(real.pop("_mug_figure"))

    def plug_seconds(name: str, category: str) -> float:
        # Plugging S_a is part of what a shapegen method costs on its pairs.
        return sum(p.get(name, 0.0) for p in libraries[category]["plug_seconds"].values())

    methods = {}
    for name in names:
        mine = [r for r in results if r.method == name]
        entry = summarize(mine, sum(plug_seconds(name, c) for c in config.categories))
        entry["kettle_part_transfer_acc"] = real["methods"][name].get("kettle_balanced_acc")
        entry["per_category"] = {
            c: summarize([r for r in mine if r.category == c], plug_seconds(name, c))
            for c in config.categories}
        entry["per_keypoint"] = {
            c: per_keypoint([r for r in mine if r.category == c], keypoint_names[c])
            for c in config.categories}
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
        "real": real,
        "pairs": pairs,
        "figure": figure.name,
        "seconds_total": time.perf_counter() - began,
    }
    save_json(metrics, out_dir / "metrics.json")
    return metrics
