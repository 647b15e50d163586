#!/usr/bin/env bash
# Generation over many demos on several nodes, two ways.
#
# As one jax.distributed run (processes split the episodes, process 0 merges):
#     sbatch --nodes=4 launch/slurm/generate.sbatch --demo '/shared/demos/hang_mug_*' \
#         --library /shared/libraries/mug --out /shared/generated/hang_mug.zarr
#
# As a job array, tasks independent of each other (each makes its share into
# <out>.parts/), then one plain run that finds every episode made and merges:
#     jid=$(sbatch --parsable --array=0-31 launch/slurm/generate.sbatch --demo ... --out ...)
#     sbatch --dependency=afterok:$jid --ntasks=1 launch/slurm/generate.sbatch --demo ... --out ...
#
# Give --demo and --library explicitly: a missing default would be built by every task.
# Every path must be on a filesystem all nodes see. A preempted or failed run (or array
# task) is resubmitted as it was: finished episodes are skipped.
#SBATCH --job-name=shapegen-generate
#SBATCH --ntasks-per-node=2
#SBATCH --time=04:00:00
#SBATCH --output=shapegen-generate-%A_%a.out
set -euo pipefail
cd "${SLURM_SUBMIT_DIR:-.}"
if [ -n "${SLURM_ARRAY_TASK_ID:-}" ]; then
  exec .venv/bin/python experiments/generate.py --cluster none \
      --share "$SLURM_ARRAY_TASK_ID/$SLURM_ARRAY_TASK_COUNT" "$@"
fi
srun --kill-on-bad-exit=1 .venv/bin/python experiments/generate.py --peer_timeout 60 "$@"
