"""Shape Library curation: the run behind `experiments/train_library.py`.

    python experiments/train_library.py --category mug

builds the default mug library (1 template and 5 shapes from the procedural family, as
in the paper's Fig. "Shapes in Library"), writes it to <workdir>/libraries/<category>/,
and writes metrics.json, config.json and a correspondence figure (points on the template
coloured by position, and their images on every shape) to
<workdir>/results/train_library_<category>/.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
import time

import jax
import numpy as np

from shapegen_jax.errors import ConfigError
from shapegen_jax.library import LibraryConfig, ShapeLibrary
from shapegen_jax.runs.workspace import Workspace, save_config
from shapegen_jax.shapes.samplers import sample_surface
from shapegen_jax.training.loop import global_shapes_mesh
from shapegen_jax.shapes import procedural
from shapegen_jax.shapes.sources import matching_seeds, resolve_shapes
from shapegen_jax.utils.config_flags import save_json
from shapegen_jax.utils import distributed
from shapegen_jax.utils.distributed import ProcessGroup
from shapegen_jax.visualization.figures import point_sets_figure


@dataclasses.dataclass(frozen=True)
class TrainLibraryConfig:
    """python experiments/train_library.py --category mug"""

    category: str = "mug"  # category of the library.
    num_shapes: int = 5  # library shapes besides the template.
    first_seed: int = 0  # procedural shapes use seeds first_seed .. first_seed + num_shapes.
    where: str = "auto"  # procedural params filter (key=value,...); auto: DEFAULT_WHERE; "": none.
    mesh_dir: str = ""  # build from these mesh files / part directories instead.
    template: str = ""  # name of the template shape (file stem); "": the first one.
    up_axis: str = "z"  # up axis of the files in mesh_dir ("y" for ShapeNet).
    front_axis: str = "auto"  # file axis that becomes +x (handle/spout); auto: from geometry; "": keep.
    metric_size: float = 0.0  # largest extent of mesh_dir shapes in metres; 0: category's.
    seed: int = 0  # run seed: network inits and batches.
    library: LibraryConfig = LibraryConfig()
    out: str = ""  # library directory; "": <workdir>/libraries/<category>.
    out_dir: str = ""  # metrics, config and figure; "": <workdir>/results/train_library_<category>.
    checkpoint_dir: str = ""  # orbax checkpoints of the fits (resumable); "": <out>.ckpt.
    figure_points: int = 3000  # template points drawn in the correspondence figure; 0: no figure.

    def library_dir(self, workspace: Workspace) -> Path:
        return Path(self.out) if self.out else workspace.library(self.category)

    def results_dir(self, workspace: Workspace) -> Path:
        return (Path(self.out_dir) if self.out_dir
                else workspace.results(f"train_library_{self.category}"))


# The default libraries' shape filters: the synthetic kettle tasks hold a side handle
# from behind, and a translation-only gripper correction cannot carry that grasp to a
# top handle (a different grasp altogether), so kettle libraries are side-handled.
DEFAULT_WHERE = {"kettle": "handle_style=side"}


# --quick: tiny settings for tests and smoke checks (explicit flags still win).
QUICK = {
    "num_shapes": 2,
    "library.samples.grid_resolution": 32,
    "library.samples.num_surface": 20000,
    "library.sdf.steps": 40,
    "library.sdf.batch_size": 1024,
    "library.sdf.steps_per_call": 20,
    "library.sdf.model.num_levels": 6,
    "library.sdf.model.log2_table_size": 12,
    "library.sdf.model.max_resolution": 64,
    "library.sdf.model.hidden_dim": 32,
    "library.warp.steps": 20,
    "library.warp.batch_size": 512,
    "library.warp.steps_per_call": 10,
    "library.warp.model.hidden_size": 16,
    "library.warp.model.steps": 4,
    "library.warp.coverage_points": 128,
    "library.warp_surface_points": 5000,
    "figure_points": 500,
}


def library_records(category: str, num_shapes: int, first_seed: int = 0, where: str = "auto",
                    **mesh_options) -> list:
    """The ShapeRecords of a library: num_shapes procedural shapes from first_seed whose
    params match `where` ("auto": DEFAULT_WHERE of the category), or mesh_options'
    mesh_dir files."""
    return resolve_shapes(category, num_shapes, first_seed=first_seed,
                          where=_where(category, where), **mesh_options)


def _where(category: str, where: str) -> str:
    """The params filter `where` stands for ("auto": the category's DEFAULT_WHERE)."""
    return DEFAULT_WHERE.get(category, "") if where == "auto" else where


def run(config: TrainLibraryConfig, workspace: Workspace = Workspace(),
        progress: bool = True, process_group: ProcessGroup = ProcessGroup()) -> dict:
    """Builds and saves the library; writes metrics.json, config.json and the figure.

    In a multi-process run (`process_group`) every process calls this: the processes
    split the GT samples of the shapes, the fits run over the global "shapes" mesh, and
    process 0 saves the library and writes the results (the others return the same
    metrics without writing)."""
    out_dir = config.results_dir(workspace)
    if process_group.multi and not config.mesh_dir:
        # Meshing is host-side work too: each process makes its share of the procedural
        # meshes into the mesh cache, then every process reads them all back.
        seeds = matching_seeds(config.category, config.num_shapes + 1, config.first_seed,
                               _where(config.category, config.where))
        for seed in distributed.partition(seeds):
            procedural.make_shape(config.category, seed)
        distributed.barrier("train_library/meshes")
    records = library_records(config.category, config.num_shapes + 1, config.first_seed,
                              config.where, mesh_dir=config.mesh_dir, up_axis=config.up_axis,
                              front_axis=config.front_axis or None,
                              metric_size=config.metric_size or None)
    if config.mesh_dir and len(records) < 2:
        raise ConfigError(f"{config.mesh_dir}: a library needs at least 2 shapes, found "
                          f"{len(records)}")
    # Written once the inputs are read: a run refused for its inputs leaves no results.
    if process_group.is_primary:
        out_dir.mkdir(parents=True, exist_ok=True)
        save_config(config, workspace, out_dir)
    template = config.template or 0
    began = time.perf_counter()
    library_dir = config.library_dir(workspace)
    checkpoint_dir = config.checkpoint_dir or str(library_dir) + ".ckpt"
    library = ShapeLibrary.build(records, template=template, config=config.library,
                                 category=config.category, seed=config.seed,
                                 checkpoint_dir=checkpoint_dir, progress=progress,
                                 sample_cache=workspace.cache(),
                                 mesh=global_shapes_mesh() if process_group.multi else None)
    seconds_total = time.perf_counter() - began
    if not process_group.is_primary:
        return {"library": str(library_dir), "num_shapes": library.num_shapes,
                "seconds_total": seconds_total}
    path = library.save(library_dir)

    figure = None
    if config.figure_points:
        figure = correspondence_figure(library, config.figure_points, out_dir / "library.png",
                                       seed=config.seed)
    num_warps = library.timings["num_warps"]
    metrics = {
        "category": library.category,
        "num_shapes": library.num_shapes,
        "template": library.names[0],
        "seconds_total": seconds_total,
        "seconds_sdf": library.timings["seconds_sdf"],
        "seconds_samples": library.timings["seconds_samples"],
        "seconds_warps": library.timings["seconds_warps"],
        "seconds_per_warp": library.timings["seconds_warps"] / num_warps,
        "num_processes": process_group.num_processes,
        "devices": jax.device_count(),
        "warps": {name: {k: v for k, v in fit.items() if k.startswith("warp_final")}
                  for name, fit in zip(library.names[1:], library.fit_metrics[1:])},
        "library": str(path),
        "figure": figure.name if figure else None,
    }
    save_json(metrics, out_dir / "metrics.json")
    return metrics


def correspondence_figure(library: ShapeLibrary, num_points: int, path: Path,
                          seed: int = 0) -> Path:
    """Points on the template coloured by position, and their images on every shape."""
    template = library.records[0]
    points, _ = sample_surface(template.mesh, num_points, seed=seed, orient=False)
    lo, hi = points.min(axis=0), points.max(axis=0)
    colors = (points - lo) / np.maximum(hi - lo, 1e-9)
    mapped = library.map_from_template(points, list(range(1, library.num_shapes)))
    return point_sets_figure([points] + list(mapped), [colors] * library.num_shapes,
                             [f"{library.names[0]} (template)"] + library.names[1:], path)
