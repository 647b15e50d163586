"""The paper's Table "Results of data realism", replay columns, on held-out test shapes,
with the observation fidelity of ShapeGen's composites.

    python experiments/table_realism.py
    python experiments/table_realism.py --eval_tasks hang_mug,serve_kettle --fidelity_every 10

    python experiments/table_realism.py --policy_tasks ''   # replay columns only

Writes results/table_realism/metrics.json (tasks.<task>.{shapegen,source},
total, fidelity_chamfer_mm_mean/p95, source_fidelity_chamfer_mm_mean, failure_reasons;
policy.tasks.<task>.{shapegen,source} for the policy columns), table.png and policy.png.
"""

from shapegen_jax.runs import table_realism
from shapegen_jax.runs.workspace import define_run_flags, run_from_flags
from shapegen_jax.utils import cli

define_run_flags(table_realism.TableRealismConfig)


def main(argv):
    del argv
    config, workspace = run_from_flags(table_realism.TableRealismConfig, table_realism.QUICK)
    metrics = table_realism.run(config, workspace)
    print(metrics["table"])
    if metrics["fidelity_frames"]:
        print(f"observation fidelity (Chamfer to ground-truth renders, "
              f"{metrics['fidelity_frames']} frames): ShapeGen "
              f"{metrics['fidelity_chamfer_mm_mean']:.2f} mm mean, "
              f"{metrics['fidelity_chamfer_mm_p95']:.2f} mm p95; source observation "
              f"{metrics['source_fidelity_chamfer_mm_mean']:.2f} mm mean")
    print(f"failure reasons: {metrics['failure_reasons']}")
    if "policy" in metrics:
        print("policy columns (closed loop on the object generated onto):")
        print(metrics["policy"]["table"])
    print(f"wrote {config.results_dir(workspace)}/metrics.json")


if __name__ == "__main__":
    cli.run(main)
