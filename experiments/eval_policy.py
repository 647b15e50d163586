"""Closed-loop evaluation of trained policies on held-out objects at the source demos'
layouts, with replay's verdicts.

    python experiments/eval_policy.py --policy policies/hang_mug --task hang_mug
    python experiments/eval_policy.py --quick          # 1 test object, 1 layout, short

Prints success per test object and per layout with failure reasons; writes metrics.json,
config.json and rollout.png (a rollout's observed point clouds) to --out_dir.
"""

from shapegen_jax.runs import eval_policy
from shapegen_jax.runs.workspace import define_run_flags, run_from_flags
from shapegen_jax.utils import cli

define_run_flags(eval_policy.EvalPolicyConfig)


def main(argv):
    del argv
    config, workspace = run_from_flags(eval_policy.EvalPolicyConfig, eval_policy.QUICK)
    metrics = eval_policy.run(config, workspace)
    for name, entry in metrics["policies"].items():
        print(f"{name}: {entry['success']}/{entry['total']} ({entry['rollouts_per_second']:.2f} "
              f"rollouts/s, {entry['inference_ms_per_chunk']:.0f} ms per chunk)")
    print(f"wrote {config.results_dir(workspace)}/metrics.json")


if __name__ == "__main__":
    cli.run(main)
