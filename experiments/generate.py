"""Function-aware generation: novel demos on every library shape, as a DP3/ManiFlow zarr.

    python experiments/generate.py --demo demos/hang_mug_0 --library libraries/mug \
        --out generated/hang_mug.zarr [--shapes all] [--scales 0.8,1.0,1.2]
    python experiments/generate.py                 # built-in hang_mug demo, default library
    python experiments/generate.py --quick --workdir /tmp/w   # tiny, < 3 minutes
    python experiments/generate.py --nofwa ...     # ablation: no function-aware alignment
    python experiments/generate.py --nogac ...     # ablation: no gripper action correction

Missing demo or library at the default paths are made first (the built-in synthetic
demo; the library with train_library.py's defaults, or its --quick settings).
Writes the zarr to --out and metrics.json, config.json, generated.png/.gif to --out_dir.
"""

from shapegen_jax.runs import generate
from shapegen_jax.runs.workspace import define_run_flags, run_from_flags
from shapegen_jax.utils import cli, distributed

define_run_flags(generate.GenerateConfig)


def main(argv):
    del argv
    config, workspace = run_from_flags(generate.GenerateConfig, generate.QUICK)
    process_group = distributed.group()
    metrics = generate.run(config, workspace, process_group=process_group)
    if not process_group.is_primary or config.share:
        print(f"share {config.share_of(process_group)}: {len(metrics['episodes'])} episodes "
              f"generated in {metrics['seconds_generate']:.1f} s into {config.zarr_path(workspace)}"
              f".parts; {'process 0 merged them' if process_group.multi else 'a plain run merges'}")
        return
    print(f"{metrics['episodes']} episodes, {metrics['frames']} frames of "
          f"{metrics['num_points']} points from {metrics['demo']} ({metrics['object']}) -> "
          f"{metrics['zarr']}; {metrics['fps']:.1f} frames/s "
          f"(plug {metrics['seconds_plug']:.1f} s)")
    print(f"wrote {config.results_dir(workspace)}/metrics.json")


if __name__ == "__main__":
    cli.run(main, multi_process=True)
