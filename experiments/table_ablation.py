"""The paper's Table "Ablation on system components", at replay level, for all four
tasks, with the correspondence baselines dropped in for the warp.

    python experiments/table_ablation.py
    python experiments/table_ablation.py --variants full,nofwa,nogac,source

Writes results/table_ablation/metrics.json (variants.<name> = {success, total},
per_task, failure_reasons) and table.png. Shares its replay cache with
table_realism.py (same --eval_* flags: the full and source rows are reused).
"""

from shapegen_jax.evaluation.tables import QUICK, TableAblationConfig, run_table_ablation
from shapegen_jax.utils import cli
from shapegen_jax.utils.config_flags import config_from_flags, define_experiment_flags

define_experiment_flags(TableAblationConfig)


def main(argv):
    del argv
    config = config_from_flags(TableAblationConfig, quick=QUICK)
    metrics = run_table_ablation(config)
    print(metrics["table"])
    print(f"failure reasons: {metrics['failure_reasons']}")
    print(f"wrote {config.out_dir}/metrics.json")


if __name__ == "__main__":
    cli.run(main)
