# Evaluation entry point: `python eval.py ckpt_path=path/to/best.ckpt data=...` or `python eval.py baseline=cv`.
defaults:
  - _self_
  - paths: default
  - data: synthetic
  - trainer: cpu
  - logger: null
  - debug: null

task_name: eval
world: {}                  # synthetic-world generator parameters (data=synthetic only; see mtpp-world --help)
seed: 42
ckpt_path: null            # a trained MTPPModule checkpoint (required unless baseline is set)
baseline: null             # cv | ca | ctrv | kalman | lane_cv: score a physics baseline instead of a checkpoint
split: test                # which split to score: train | val | test
save_predictions: true     # write predictions.npz (scene, instance, keyframe, world paths, probabilities)
debug_tracebacks: false

trainer:
  logger: false
  enable_checkpointing: false

hydra:
  run:
    dir: outputs/${task_name}/${now:%Y-%m-%d_%H-%M-%S}
  job:
    chdir: false
