# @package _global_
# Real traffic: pre-train on the (calibrated) synthetic world with scale augmentation, then fine-tune the lane
# classifier, with the offsets' per-step factors fitted by least squares, on every ScenarioNet scene of
# data.dataroot, split by scene into train and val (4:1 for the 5 shared nuScenes-mini scenes).
#   python train.py experiment=real data.dataroot=DIR
# The pre-training is cached by its config and code (mtpp.stages), so folds and reruns share it; it uses this
# run's model, processing and augmentation. Options beyond the paper (each one an ablation in the README's
# cross-validation): decoding relative to the constant-velocity path, gated for standing cars; the MSE on the scale
# of position_scale^2; lane-label smoothing; scale augmentation; a fine-tuning that leaves the paths' network as
# pre-trained (fine-tuning all of it on 4 real scenes made held-out scenes worse, most of all a fast road) but for
# the lane classifier and one factor per future step and speed band on the offsets from CV (model.offset_scale,
# model.offset_bands), least squares on the training scenes, each kept only as far as a nested
# leave-one-training-scene-out says it carries over to a scene it was not fitted on (shrink); and each band's
# factors shrink toward CV or toward LANE_CV (constant velocity along the car's own lane), whichever that nested
# choice scores better (model.lane_prior).
defaults:
  - override /data: scenarionet
model:
  d_model: 64
  encoder_layers: 2
  decoder_layers: 2
  heads: 4
  ff_dim: 256
  prior: cv
  prior_gate: 0.5              # m per step (1 m/s): slower agents keep a share of the offsets, a standing one none
  mse_scale: 100.0
  label_smoothing: 0.1
  lr: 2.0e-4                   # fine-tuning (the pre-training uses the paper's 5e-4, below)
  offset_scale: true           # per-step factors on the offsets, fitted by the fine-tuning (the shrinkage toward CV)
  offset_bands: [8.0]          # m/s: factors of their own below and from 8 m/s (the realism report's "fast")
  lane_prior: true             # each band shrinks toward CV or LANE_CV, as the nested choice says
  freeze: [motion_encoder, map_encoder, fusion, memory_proj, cond_proj, decoder]  # fine-tune the classifier + factors
data:
  batch_size: 64
  scale: [0.8, 1.5]            # speeds beyond the world's: its moving speed p90 is ~0.75x the real scenes
  split: {kind: random, ratios: [0.8, 0.2, 0.0], seed: 0}
pretrain:
  overrides:
    - data=synthetic
    - trainer.max_epochs=8
    - data.batch_size=128
    - data.max_eval_samples=2000
    - test=false
    - model.lr=5.0e-4            # the paper's rate for pre-training (optimiser keys may differ)
callbacks:
  offset_scale_fit:            # the offsets' factors: least squares on the training split before epoch 1, then fixed,
    _target_: mtpp.callbacks.FitOffsetScale   # each shrunk by the multiplier a leave-one-training-scene-out picks
    shrink: [0.0, 0.25, 0.5, 0.75, 1.0]
    lambdas: [0.1, 1.0, 10.0, 100.0, 1000.0, 10000.0, 100000.0]  # model.offset_ridge instead: ridge strengths
trainer:
  max_epochs: 20
test: false                    # no test split here; `python -m mtpp.crossval` tests on held-out scenes
baseline_rows: [cv, ca, ctrv, kalman, lane_cv]
