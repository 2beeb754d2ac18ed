# @package _global_
# Loss weight: alpha * MSE (m^2) + (1 - alpha) * CE (nats); the paper does not state its alpha.
#   python train.py -m sweep=alpha [experiment=quick]
defaults:
  - _common
hydra:
  sweep:
    dir: multirun/alpha/${now:%Y-%m-%d_%H-%M-%S}
  sweeper:
    params:
      model.alpha: 0.1,0.3,0.5,0.7,0.9   # 5 runs; 0.5 is the default
      model: lane
      decoding: ar
