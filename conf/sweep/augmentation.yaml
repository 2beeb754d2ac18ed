# @package _global_
# Training-set augmentation: random k*15 deg rotation on/off x turn upsampling off/on (paper: both on, 6x).
#   python train.py -m sweep=augmentation [experiment=quick]
defaults:
  - _common
hydra:
  sweep:
    dir: multirun/augmentation/${now:%Y-%m-%d_%H-%M-%S}
  sweeper:
    params:
      data.rotation: true,false      # 2 x 2 = 4 runs
      data.turn_upsampling: 1,6      # turning samples drawn this many times as often (1 = off)
      model: lane
      decoding: ar
