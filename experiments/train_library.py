"""Builds a Shape Library: neural SDFs of every shape and warps from the template.

    python experiments/train_library.py --category mug
    python experiments/train_library.py --category mug --mesh_dir ../shared/meshes/mug \
        --up_axis y --front_axis=-z --out libraries/shapenet_mug

Writes the library to --out (default libraries/<category>/) and metrics.json,
config.json and library.png to --out_dir (default results/train_library_<category>/).
"""

from shapegen_jax.library.curation import QUICK, TrainLibraryConfig, run_train_library
from shapegen_jax.utils import cli
from shapegen_jax.utils.config_flags import config_from_flags, define_experiment_flags

define_experiment_flags(TrainLibraryConfig)


def main(argv):
    del argv
    config = config_from_flags(TrainLibraryConfig, quick=QUICK)
    metrics = run_train_library(config)
    print(f"library {metrics['library']}: {metrics['num_shapes']} shapes, template "
          f"{metrics['template']}; seconds_total={metrics['seconds_total']:.1f} "
          f"seconds_sdf={metrics['seconds_sdf']:.1f} "
          f"seconds_per_warp={metrics['seconds_per_warp']:.1f}")
    print(f"wrote {config.results_dir()}/metrics.json")


if __name__ == "__main__":
    cli.run(main)
