#!/usr/bin/env bash
# Table 5 (FDE of MTPP without map, with the raster, with lanes; AR): the `ablation` sweep (3 jobs), then the tables.
#   sweeps/table_5.sh experiment=quick
#   sweeps/slurm.sh sweeps/table_5.sh data=nuscenes data.dataroot=/data/nuscenes trainer=gpu
set -euo pipefail
source "$(dirname "$0")/lib.sh"
run_sweep ablation "$@"
