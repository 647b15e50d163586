"""The neural-SDF benchmark, the run behind `experiments/fit_sdfs.py`.

    python experiments/fit_sdfs.py --category mug --num_shapes 6

Fits K shapes' SDFs in one vmapped run, then measures, at each shape's real size:
Chamfer-L1 of the marching-cubes surface against the ground-truth mesh, SDF error on
held-out near-surface points, normal consistency, the wall time per shape, and the
speed-up of the vmapped fit over fitting the same K shapes one after another.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
import time

import numpy as np

from shapegen_jax.errors import ConfigError
from shapegen_jax.evaluation.reconstruction import evaluate_reconstructions
from shapegen_jax.runs.workspace import Workspace, save_config
from shapegen_jax.shapes.sample_cache import training_samples
from shapegen_jax.shapes.samplers import SDFSampleConfig
from shapegen_jax.shapes.sources import ShapeRecord, resolve_shapes
from shapegen_jax.training.fit_sdf import SDFFitConfig, fit_sdfs, shape_keys, stack_samples
from shapegen_jax.utils.config_flags import save_json
from shapegen_jax.utils.device import device_description
from shapegen_jax.visualization.figures import mesh_grid_figure


@dataclasses.dataclass(frozen=True)
class FitSDFsConfig:
    """python experiments/fit_sdfs.py --category mug --num_shapes 6"""

    category: str = "mug"  # shape category (procedural family, or metric size of meshes).
    num_shapes: int = 6  # K, shapes fitted together.
    first_seed: int = 0  # procedural shapes use seeds first_seed .. first_seed + K - 1.
    mesh_dir: str = ""  # fit these mesh files / part directories instead of procedural ones.
    up_axis: str = "z"  # up axis of the files in mesh_dir ("y" for ShapeNet).
    front_axis: str = "auto"  # file axis that becomes +x (handle/spout); auto: from geometry; "": keep.
    metric_size: float = 0.0  # largest extent of mesh_dir shapes in metres; 0: category's.
    seed: int = 0  # run seed: network init and batches.
    samples: SDFSampleConfig = SDFSampleConfig()
    fit: SDFFitConfig = SDFFitConfig()
    eval_resolution: int = 160  # marching-cubes grid resolution for the Chamfer metric.
    eval_points: int = 50000  # surface points per mesh for Chamfer and normal consistency.
    loop_baseline: bool = True  # also fit the K shapes one by one, for the speed-up.
    out_dir: str = ""  # where metrics.json, config.json and the PNG go; "": <workdir>/results/fit_sdfs.

    def results_dir(self, workspace: Workspace) -> Path:
        return Path(self.out_dir) if self.out_dir else workspace.results("fit_sdfs")
    checkpoint_dir: str = ""  # orbax checkpoints of the vmapped fit, resumable; "" for none.

    def __post_init__(self):
        if self.eval_resolution < 16:
            raise ConfigError(f"eval_resolution must be >= 16, got {self.eval_resolution}")


# --quick: tiny settings for tests and smoke checks (explicit flags still win).
QUICK = {
    "num_shapes": 2,
    "samples.grid_resolution": 32,
    "samples.num_surface": 20000,
    "fit.steps": 40,
    "fit.batch_size": 1024,
    "fit.steps_per_call": 20,
    "fit.model.num_levels": 6,
    "fit.model.log2_table_size": 12,
    "fit.model.max_resolution": 64,
    "fit.model.hidden_dim": 32,
    "eval_resolution": 48,
    "eval_points": 5000,
}


def load_records(config: FitSDFsConfig) -> list[ShapeRecord]:
    return resolve_shapes(config.category, config.num_shapes, first_seed=config.first_seed,
                          mesh_dir=config.mesh_dir, up_axis=config.up_axis,
                          front_axis=config.front_axis or None,
                          metric_size=config.metric_size or None)


def run(config: FitSDFsConfig, workspace: Workspace = Workspace(), progress: bool = True
        ) -> dict:
    """Runs the benchmark; writes metrics.json, config.json and a PNG into out_dir."""
    out_dir = config.results_dir(workspace)
    out_dir.mkdir(parents=True, exist_ok=True)
    save_config(config, workspace, out_dir)
    records = load_records(config)
    names = [r.name for r in records]

    cache = workspace.cache()
    sample_sets = [training_samples(r.mesh_unit, config.samples, cache_dir=cache)
                   for r in records]
    data = stack_samples([s.points for s in sample_sets], [s.sdf for s in sample_sets])
    keys = shape_keys(config.seed, len(records))
    result = fit_sdfs(data, keys, config.fit, checkpoint_dir=config.checkpoint_dir or None,
                      progress=progress, names=names)

    loop_seconds = None
    if config.loop_baseline and len(records) > 1:
        began = time.perf_counter()
        for k in range(len(records)):
            single = stack_samples([sample_sets[k].points], [sample_sets[k].sdf])
            fit_sdfs(single, keys[k:k + 1], config.fit, progress=False)
        loop_seconds = time.perf_counter() - began

    held_out = [training_samples(r.mesh_unit, config.samples, held_out=True, cache_dir=cache)
                for r in records]
    per_shape = evaluate_reconstructions(config.fit.model, result.params, records, held_out,
                                         config.eval_resolution, config.eval_points,
                                         config.seed)
    meshes = per_shape.pop("meshes")
    figure = mesh_grid_figure([[r.mesh for r in records], meshes],
                              ["ground truth", "neural SDF"], names,
                              out_dir / "reconstructions.png")
    metrics = {
        "chamfer_l1_mm_mean": float(np.mean(per_shape["chamfer_l1_mm"])),
        "chamfer_l1_mm_max": float(np.max(per_shape["chamfer_l1_mm"])),
        "sdf_mae_mm_mean": float(np.mean(per_shape["sdf_mae_mm"])),
        "normal_consistency_mean": float(np.mean(per_shape["normal_consistency"])),
        "seconds_per_shape": result.seconds / len(records),
        "seconds_fit_total": result.seconds,
        "vmapped_vs_loop_speedup": (loop_seconds / result.seconds) if loop_seconds else None,
        "seconds_loop_total": loop_seconds,
        "num_shapes": len(records),
        "device": device_description(),
        "final_loss_mean": float(result.losses[:, -1].mean()),
        "per_shape": {name: {key: values[k] for key, values in per_shape.items()}
                      for k, name in enumerate(names)},
        "figure": figure.name,
    }
    save_json(metrics, out_dir / "metrics.json")
    return metrics
