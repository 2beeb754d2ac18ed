# @package _global_
# Turn-upsampling factor sweep (rotation on): how much oversampling of turning samples helps.
#   python train.py -m sweep=upsampling [experiment=quick]
defaults:
  - _common
hydra:
  sweep:
    dir: multirun/upsampling/${now:%Y-%m-%d_%H-%M-%S}
  sweeper:
    params:
      data.turn_upsampling: 1,3,6,12   # 4 runs; 6 is the default
      data.rotation: "true"
      model: lane
      decoding: ar
