#!/usr/bin/env bash
# Tables 1-2 (ADE / FDE of MTPP with lanes, NAR vs AR): the `decoding` sweep (2 jobs), then the tables.
#   sweeps/table_1_2.sh experiment=quick                         # any train.py overrides, e.g. a launcher:
#   sweeps/joblib.sh 2 sweeps/table_1_2.sh experiment=quick
set -euo pipefail
source "$(dirname "$0")/lib.sh"
run_sweep decoding "$@"
