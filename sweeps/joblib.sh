#!/usr/bin/env bash
# Launcher recipe: run a table script's jobs as N parallel local processes (Hydra's joblib launcher,
# `pip install -e ".[sweep]"`); one torch thread per job. Build the cache first (one job with debug=fdr).
#   sweeps/joblib.sh N sweeps/table_5.sh [overrides...]
set -euo pipefail
n="$1"
script="$2"
shift 2
OMP_NUM_THREADS="${OMP_NUM_THREADS:-1}" exec "$script" hydra/launcher=joblib "hydra.launcher.n_jobs=$n" "$@"
