"""Function-aware generation: novel demos on every library shape, as a DP3/ManiFlow zarr.

    python experiments/generate.py --demo demos/hang_mug_0 --library libraries/mug \
        --out generated/hang_mug.zarr [--shapes all] [--scales 0.8,1.0,1.2]
    python experiments/generate.py                 # built-in hang_mug demo, default library
    python experiments/generate.py --quick --out X.zarr --out_dir Y   # tiny, < 3 minutes
    python experiments/generate.py --nofwa ...     # ablation: no function-aware alignment
    python experiments/generate.py --nogac ...     # ablation: no gripper action correction

Missing demo or library at the default paths are made first (the built-in synthetic
demo; the library with train_library.py's defaults, or its --quick settings).
Writes the zarr to --out and metrics.json, config.json, generated.png/.gif to --out_dir.
"""

from absl import flags

from shapegen_jax.generation.pipeline import QUICK, GenerateConfig, run_generate
from shapegen_jax.utils import cli
from shapegen_jax.utils.config_flags import config_from_flags, define_experiment_flags

define_experiment_flags(GenerateConfig)


def main(argv):
    del argv
    config = config_from_flags(GenerateConfig, quick=QUICK)
    metrics = run_generate(config, quick=flags.FLAGS.quick)
    print(f"{metrics['episodes']} episodes, {metrics['frames']} frames of "
          f"{metrics['num_points']} points from {metrics['demo']} ({metrics['object']}) -> "
          f"{metrics['zarr']}; {metrics['fps']:.1f} frames/s "
          f"(plug {metrics['seconds_plug']:.1f} s)")
    print(f"wrote {config.results_dir()}/metrics.json")


if __name__ == "__main__":
    cli.run(main)
