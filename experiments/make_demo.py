"""Records source demos in the synthetic tabletop world with the scripted expert.

    python experiments/make_demo.py --task hang_mug --num_demos 5
    python experiments/make_demo.py --task pour_water --out_dir demos --seed 10
    python experiments/make_demo.py --quick --task serve_kettle --out_dir /tmp/demos

Writes <out_dir>/<task>_<i> (i < num_demos): a source-demo folder (depth, masks, poses,
actions, gripper widths, empty depth, mesh, annotation.json) plus world.json.
"""

from shapegen_jax.demo.synthetic.make import QUICK, MakeDemoConfig, run_make_demo
from shapegen_jax.utils import cli
from shapegen_jax.utils.config_flags import config_from_flags, define_experiment_flags

define_experiment_flags(MakeDemoConfig)


def main(argv):
    del argv
    config = config_from_flags(MakeDemoConfig, quick=QUICK)
    metrics = run_make_demo(config)
    print(f"{len(metrics['demos'])} {config.task} demos in {config.out_dir}: frames "
          f"{metrics['frames']}; {1000 * metrics['seconds_per_frame']:.1f} ms per frame "
          "(render + write)")


if __name__ == "__main__":
    cli.run(main)
