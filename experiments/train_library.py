"""Builds a Shape Library: neural SDFs of every shape and warps from the template.

    python experiments/train_library.py --category mug
    python experiments/train_library.py --category mug --mesh_dir ../shared/meshes/mug \
        --up_axis y --front_axis=-z --out libraries/shapenet_mug

Writes the library to --out (default libraries/<category>/) and metrics.json,
config.json and library.png to --out_dir (default results/train_library_<category>/).
"""

from shapegen_jax.runs import train_library
from shapegen_jax.runs.workspace import define_run_flags, run_from_flags
from shapegen_jax.utils import cli, distributed

define_run_flags(train_library.TrainLibraryConfig)


def main(argv):
    del argv
    config, workspace = run_from_flags(train_library.TrainLibraryConfig, train_library.QUICK)
    process_group = distributed.group()
    metrics = train_library.run(config, workspace, process_group=process_group)
    if not process_group.is_primary:
        return
    print(f"library {metrics['library']}: {metrics['num_shapes']} shapes, template "
          f"{metrics['template']}; seconds_total={metrics['seconds_total']:.1f} "
          f"seconds_sdf={metrics['seconds_sdf']:.1f} "
          f"seconds_per_warp={metrics['seconds_per_warp']:.1f}")
    print(f"wrote {config.results_dir(workspace)}/metrics.json")


if __name__ == "__main__":
    cli.run(main, multi_process=True)
