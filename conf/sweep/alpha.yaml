# @package _global_
# Loss weight: alpha * MSE (m^2) / mse_scale + (1 - alpha) * CE (nats); the paper does not state its alpha.
#   python train.py -m sweep=alpha [experiment=quick]
#   python -m mtpp.report --run-missing --experiment tables --sweeps alpha --seeds 0 1   # 2 seeds, tabled
defaults:
  - _common
hydra:
  sweep:
    dir: multirun/alpha/${now:%Y-%m-%d_%H-%M-%S}
  sweeper:
    params:
      model.alpha: 0.01,0.03,0.1,0.3,0.5,0.9   # MSE weight, about a log scale; 0.5 is the default
      model.mse_scale: 1,100                   # m^2: 1 = raw MSE (paper); 100 = position_scale^2, MSE normalised to O(1) like the CE
      model: lane                              # 6 x 2 = 12 runs
      decoding: ar
