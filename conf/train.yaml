# Training entry point: `python train.py model=lane decoding=ar`. The defaults list is the table of contents.
defaults:
  - _self_
  - paths: default
  - data: synthetic        # synthetic | nuscenes | scenarionet
  - model: lane            # none | map | lane
  - decoding: ar           # ar | nar  (sets model.decoding)
  - trainer: cpu           # cpu | gpu | ddp
  - logger: tensorboard    # tensorboard | csv
  - callbacks: default
  - experiment: null       # small @package _global_ diffs, e.g. experiment=quick
  - debug: null            # fdr | overfit | tiny
  - sweep: null            # with -m: ablation | decoding | alpha | augmentation | upsampling (conf/sweep/, sweeps/)

task_name: train
world: {}                  # synthetic-world generator parameters (data=synthetic only; see mtpp-world --help)
seed: 42                   # seeds torch, numpy, python and dataloader workers
ckpt_path: null            # resume: a path, or "last" for <run dir>/checkpoints/last.ckpt
init_from: null            # fine-tune: weights only (new optimiser) from this checkpoint; must fit the model config
pretrain: null             # pre-train first, then init_from its best checkpoint (cached): {overrides: [...]}, see experiment=real
test: true                 # test the best checkpoint after fitting
baseline_rows: [cv]        # physics baselines printed beside MTPP on the same test samples
debug_tracebacks: false    # true: show full tracebacks instead of the one-line error

hydra:
  run:
    dir: outputs/${task_name}/${now:%Y-%m-%d_%H-%M-%S}
  sweep:
    dir: multirun/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}_${hydra.job.override_dirname}
  job:
    chdir: false
