#!/usr/bin/env bash
# A Shape Library built by several nodes as one jax.distributed run.
#
#     sbatch --nodes=4 launch/slurm/train_library.sbatch --category mug --num_shapes 200 \
#         --workdir /shared/shapegen
#
# One task per node; srun starts them and jax.distributed.initialize() finds the
# coordinator, the process count and each task's index from SLURM's environment
# (utils/distributed.py, --cluster auto). The workdir must be on a filesystem every node
# sees: the processes split the shapes' GT samples through its sample cache, write the
# fits' orbax checkpoints there, and process 0 saves the library. Resubmitting the same
# command resumes from the checkpoints.
#SBATCH --job-name=shapegen-library
#SBATCH --ntasks-per-node=1
#SBATCH --time=04:00:00
#SBATCH --output=shapegen-library-%j.out
set -euo pipefail
cd "${SLURM_SUBMIT_DIR:-.}"
# On GPU nodes add e.g. #SBATCH --gpus-per-node=1 (jax[cuda] installed); on CPU nodes
# each task sees its node's cores as one device unless --cpu_devices is given.
srun --kill-on-bad-exit=1 .venv/bin/python experiments/train_library.py \
    --peer_timeout 60 "$@"
