#!/usr/bin/env bash
# Slurm wrapper: submit a table script's jobs to Slurm, one job per grid point (Hydra's submitit launcher,
# `pip install -e ".[sweep]"`), from a login node; logs in <sweep dir>/.submitit/. Resources from the
# environment: PARTITION (gpu), GPUS (1), CPUS (8), MEM_GB (64), TIME_MIN (720).
#   PARTITION=a100 sweeps/slurm.sh sweeps/table_5.sh data=nuscenes data.dataroot=/data/nuscenes trainer=gpu
set -euo pipefail
script="$1"
shift
exec "$script" hydra/launcher=submitit_slurm "hydra.launcher.partition=${PARTITION:-gpu}" \
    "hydra.launcher.gpus_per_node=${GPUS:-1}" "hydra.launcher.cpus_per_task=${CPUS:-8}" \
    "hydra.launcher.mem_gb=${MEM_GB:-64}" "hydra.launcher.timeout_min=${TIME_MIN:-720}" "$@"
