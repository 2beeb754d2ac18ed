# @package _global_
# experiment=real pre-trained on the generator-v2 world (before the fast-traffic calibration of "Real traffic,
# round 2": curves and turns at 1.8 m/s^2 lateral, 1.5 m/s^2 of slowing before them, blocks of 115-165 m), bit for
# bit that world (its folder key): the crossval method world-v2, an ablation of the world's calibration.
defaults:
  - real
pretrain:
  overrides:
    - data=synthetic
    - trainer.max_epochs=8
    - data.batch_size=128
    - data.max_eval_samples=2000
    - test=false
    - model.lr=5.0e-4
    - +world.curve_accel=1.8
    - +world.turn_accel=1.8
    - +world.approach_decel=1.5
    - +world.block=[115,165]
