# Score physics baselines and prediction files on the same samples of one split:
# `python -m mtpp.compare 'predictions={MTPP: outputs/eval/.../predictions.npz}' baselines=[cv,kalman]`
defaults:
  - _self_
  - paths: default
  - data: synthetic
  - debug: null

task_name: compare
world: {}                  # synthetic-world generator parameters (data=synthetic only; see mtpp-world --help)
seed: 42
split: test                        # which split to score: train | val | test
baselines: [cv, ca, ctrv, kalman, lane_cv]  # physics baselines computed on the fly ([] = none)
predictions: null                  # {method name: predictions.npz of eval.py (world paths)}; null = none
debug_tracebacks: false

hydra:
  run:
    dir: outputs/${task_name}/${now:%Y-%m-%d_%H-%M-%S}
  job:
    chdir: false
