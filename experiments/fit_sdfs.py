"""Fits neural SDFs for K shapes at once and measures them.

    python experiments/fit_sdfs.py --category mug --num_shapes 6
    python experiments/fit_sdfs.py --mesh_dir ../shared/meshes/mug --up_axis y \
        --front_axis=-z --num_shapes 3 --out_dir results/fit_sdfs_shapenet_mug

Writes metrics.json, config.json and reconstructions.png into --out_dir.
"""

from shapegen_jax.runs import fit_sdfs
from shapegen_jax.runs.workspace import define_run_flags, run_from_flags
from shapegen_jax.utils import cli

define_run_flags(fit_sdfs.FitSDFsConfig)


def main(argv):
    del argv
    config, workspace = run_from_flags(fit_sdfs.FitSDFsConfig, fit_sdfs.QUICK)
    metrics = fit_sdfs.run(config, workspace)
    print(f"chamfer_l1_mm_mean={metrics['chamfer_l1_mm_mean']:.3f} "
          f"chamfer_l1_mm_max={metrics['chamfer_l1_mm_max']:.3f} "
          f"sdf_mae_mm_mean={metrics['sdf_mae_mm_mean']:.3f} "
          f"normal_consistency_mean={metrics['normal_consistency_mean']:.4f} "
          f"seconds_per_shape={metrics['seconds_per_shape']:.1f} "
          f"speedup={metrics['vmapped_vs_loop_speedup']}")
    print(f"wrote {config.results_dir(workspace)}/metrics.json")


if __name__ == "__main__":
    cli.run(main)
