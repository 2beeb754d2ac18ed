# @package _global_
# Table 5: MTPP without map, with the drivable-area raster and with the lanes (all auto-regressive).
#   python train.py -m sweep=ablation [experiment=quick] [data=nuscenes data.dataroot=...]
defaults:
  - _common
hydra:
  sweep:
    dir: multirun/ablation/${now:%Y-%m-%d_%H-%M-%S}
  sweeper:
    params:
      model: none,map,lane   # 3 runs: the map input of Table 5
      decoding: ar           # the paper's choice for every model (Tables 3-5)
