"""The paper's appendix table "Analysis of SR Variance" (hang_mug): repeated rollouts
per initial configuration, each after a full reset with small variation.

    python experiments/table_sr_variance.py
    python experiments/table_sr_variance.py --repeats 10 --depth_noise 0.002
    python experiments/table_sr_variance.py --quick

Reuses the main table's hang_mug policies (--policy_seed, 0) when table_main.py has trained them,
else trains them. Writes results/table_sr_variance/metrics.json
(rows.<policy>.per_position = [{success, total}]), config.json and table.png.
"""

from shapegen_jax.runs import table_sr_variance
from shapegen_jax.runs.workspace import define_run_flags, run_from_flags
from shapegen_jax.utils import cli

define_run_flags(table_sr_variance.TableSRVarianceConfig)


def main(argv):
    del argv
    config, workspace = run_from_flags(table_sr_variance.TableSRVarianceConfig,
                                       table_sr_variance.QUICK)
    metrics = table_sr_variance.run(config, workspace)
    for name, row in metrics["rows"].items():
        print(f"{name}: {row['success']}/{row['total']}; repeatable configurations "
              f"{row['repeatable_positions']}/{len(row['per_position'])}")
    print(f"wrote {config.results_dir(workspace)}/metrics.json")


if __name__ == "__main__":
    cli.run(main)
