# @package _global_
# experiment=real pre-trained on the round-2 world of "Real traffic, round 2": curves at 3.0 m/s^2 of lateral
# acceleration, junction turns at 1.5, slowing at 1.0 m/s^2 before them, street blocks of 160-260 m (the default
# world is generator v2's: 1.8, 1.8, 1.5, 115-165 m). Its fast band's braking and CV error are closer to the real
# scenes' (docs/data.md), but the recipe pre-trained on it is worse on them: the crossval method world-round2.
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
    - +world.curve_accel=3.0
    - +world.turn_accel=1.5
    - +world.approach_decel=1.0
    - +world.block=[160,260]
