"""The paper's Table "Ablation on system components", at replay level, for all four
tasks, with the correspondence baselines dropped in for the warp.

    python experiments/table_ablation.py
    python experiments/table_ablation.py --variants full,nofwa,nogac,source

Writes results/table_ablation/metrics.json (variants.<name> = {success, total},
per_task, failure_reasons) and table.png. Shares its replay cache with
table_realism.py (same --eval_* flags: the full and source rows are reused).

The policy rows (policy.variants.<name> for full, nofwa, nogac, source; hang_mug,
--policy_tasks for more) train policies on each variant's generated data and run them
closed-loop on table_main.py's cell; full and source are table_main's policies.
--policy_rows '' skips them.
"""

from shapegen_jax.runs import table_ablation
from shapegen_jax.runs.workspace import define_run_flags, run_from_flags
from shapegen_jax.utils import cli

define_run_flags(table_ablation.TableAblationConfig)


def main(argv):
    del argv
    config, workspace = run_from_flags(table_ablation.TableAblationConfig, table_ablation.QUICK)
    metrics = table_ablation.run(config, workspace)
    print(metrics["table"])
    print(f"failure reasons: {metrics['failure_reasons']}")
    if "policy" in metrics:
        print("policy rows: " + ", ".join(f"{row} {cell['success']}/{cell['total']}" for row, cell
                                          in metrics["policy"]["variants"].items()))
    print(f"wrote {config.results_dir(workspace)}/metrics.json")


if __name__ == "__main__":
    cli.run(main)
