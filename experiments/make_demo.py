"""Records source demos in the synthetic tabletop world with the scripted expert.

    python experiments/make_demo.py --task hang_mug --num_demos 5
    python experiments/make_demo.py --task pour_water --out_dir demos --seed 10
    python experiments/make_demo.py --quick --task serve_kettle --out_dir /tmp/demos

Writes <out_dir>/<task>_<i> (i < num_demos): a source-demo folder (depth, masks, poses,
actions, gripper widths, empty depth, mesh, annotation.json) plus world.json.
"""

from shapegen_jax.runs import make_demo
from shapegen_jax.runs.workspace import define_run_flags, run_from_flags
from shapegen_jax.utils import cli

define_run_flags(make_demo.MakeDemoConfig)


def main(argv):
    del argv
    config, workspace = run_from_flags(make_demo.MakeDemoConfig, make_demo.QUICK)
    metrics = make_demo.run(config, workspace)
    print(f"{len(metrics['demos'])} {config.task} demos in {config.demos_dir(workspace)}: frames "
          f"{metrics['frames']}; {1000 * metrics['seconds_per_frame']:.1f} ms per frame "
          "(render + write)")


if __name__ == "__main__":
    cli.run(main)
