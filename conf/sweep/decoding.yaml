# @package _global_
# Tables 1-2: MTPP (lanes) trained auto-regressively vs with teacher forcing (non-auto-regression).
#   python train.py -m sweep=decoding [experiment=quick]
defaults:
  - _common
hydra:
  sweep:
    dir: multirun/decoding/${now:%Y-%m-%d_%H-%M-%S}
  sweeper:
    params:
      decoding: ar,nar       # 2 runs
      model: lane
