"""Trains ManiFlow-style flow policies on generated (and source) demos.

    python experiments/train_policy.py --data generated/hang_mug_0.zarr --out policies/x
    python experiments/train_policy.py --seeds 0,1 --fit_steps 3000 --observation_num_points 128
    python experiments/train_policy.py --quick        # tiny model, 40 steps

Writes <out>/seed_<s>/{policy.json, params.msgpack} per seed, and metrics.json
(training seconds, losses, held-out EE position error) and config.json to --out_dir.
"""

from shapegen_jax.runs import train_policy
from shapegen_jax.runs.workspace import define_run_flags, run_from_flags
from shapegen_jax.utils import cli

define_run_flags(train_policy.TrainPolicyConfig)


def main(argv):
    del argv
    config, workspace = run_from_flags(train_policy.TrainPolicyConfig, train_policy.QUICK)
    metrics = train_policy.run(config, workspace)
    print(f"{len(metrics['policies'])} policies on {metrics['train_frames']} frames "
          f"({metrics['windows']} windows), {metrics['num_params']} parameters each: "
          f"{metrics['seconds_train']:.1f} s ({1000 * metrics['seconds_per_step']:.0f} ms/step)")
    for seed, entry in metrics["policies"].items():
        error = entry.get("heldout_position_error_mm")
        print(f"  seed {seed}: flow {entry['flow_loss']:.3g}, consistency "
              f"{entry['consistency_loss']:.3g}"
              + (f", held-out EE position error {error:.1f} mm" if error is not None else "")
              + f" -> {entry['folder']}")


if __name__ == "__main__":
    cli.run(main)
