# Sourced by the table scripts: run_sweep <conf/sweep name> [Hydra overrides...] runs that multirun from the
# current folder (runs go to multirun/<sweep>/<time>/), then rebuilds the tables from every run there
# (reports/tables.md, .csv). PY picks the interpreter (default: python).
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
PY="${PY:-python}"

run_sweep() {
    local sweep="$1"
    shift
    "$PY" "$ROOT/train.py" -m "sweep=$sweep" "$@"
    "$PY" -m mtpp.report
}
