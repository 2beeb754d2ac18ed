# Checkpoints (best by val/FDE_6s; last.ckpt every epoch and every N steps), non-finite loss guard, lr, progress bar.
model_checkpoint:
  _target_: lightning.pytorch.callbacks.ModelCheckpoint
  dirpath: ${paths.output_dir}/checkpoints
  filename: "epoch{epoch:03d}-fde{val/FDE_6s:.3f}"
  auto_insert_metric_name: false
  monitor: val/FDE_6s          # best model = lowest 6 s final displacement error on val
  mode: min
  save_last: false             # last.ckpt is written by last_checkpoint below
  save_top_k: 1
last_checkpoint:
  _target_: lightning.pytorch.callbacks.ModelCheckpoint
  dirpath: ${paths.output_dir}/checkpoints
  monitor: null                # no metric: a plain "latest state", for ckpt_path=last
  save_last: true              # last.ckpt
  save_top_k: 0
  every_n_train_steps: 100     # optimizer steps between last.ckpt refreshes (also written at epoch end)
finite_loss:
  _target_: mtpp.callbacks.FiniteLossGuard
  max_ids: 5                   # samples (row and scene/instance/keyframe) named in the error
lr_monitor:
  _target_: lightning.pytorch.callbacks.LearningRateMonitor
  logging_interval: step
progress:
  _target_: lightning.pytorch.callbacks.TQDMProgressBar
  refresh_rate: 10             # batches between progress-bar updates
timer:                         # the training clock (Lightning's Timer): trainer.max_time's cap, val_curve's minutes
  _target_: lightning.pytorch.callbacks.Timer
  duration: ${trainer.max_time}  # DD:HH:MM:SS or null (no cap); resumes add up (the clock is in the checkpoints)
  interval: step               # the cap is checked after every optimizer step
val_curve:                     # val FDE@6s against wall-clock minutes, after every validation (docs/training-budget.md)
  _target_: mtpp.callbacks.ValCurve
  path: ${paths.output_dir}/val_curve.csv
  monitor: val/FDE_6s
