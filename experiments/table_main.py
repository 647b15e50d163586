"""The paper's main table, policy level: source vs +ShapeGen policies on held-out shapes.

    python experiments/table_main.py
    python experiments/table_main.py --tasks hang_mug --policy_seeds 0,1,2
    python experiments/table_main.py --quick        # one task, one demo, tiny policies

Generates the policies' data where missing (the 5 source demos and 15 generated
episodes from each, at --policy_stored_points), trains every policy of a task as one
population, runs each closed-loop on 4 held-out instances at the 5 source layouts, and
writes results/table_main/metrics.json (tasks.<task>.<policy> = {success, total,
per_instance, per_seed}), config.json and table.png. Finished policies and judged
cells are reused when the run is started again.
"""

from shapegen_jax.runs import table_main
from shapegen_jax.runs.workspace import define_run_flags, run_from_flags
from shapegen_jax.utils import cli

define_run_flags(table_main.TableMainConfig)


def main(argv):
    del argv
    config, workspace = run_from_flags(table_main.TableMainConfig, table_main.QUICK)
    metrics = table_main.run(config, workspace)
    print(metrics["table"])
    print(f"training {metrics['seconds_train_per_policy']} s per policy, "
          f"{metrics['rollouts_per_second']} rollouts/s, "
          f"{metrics['inference_ms_per_chunk']} ms per chunk; "
          f"{metrics['seconds_total']:.0f} s in all")
    print(f"wrote {config.results_dir(workspace)}/metrics.json")


if __name__ == "__main__":
    cli.run(main)
