# Checkpoints (last + best by val/FDE_6s), lr logging, a rich-free progress bar.
model_checkpoint:
  _target_: lightning.pytorch.callbacks.ModelCheckpoint
  dirpath: ${paths.output_dir}/checkpoints
  filename: "epoch{epoch:03d}-fde{val/FDE_6s:.3f}"
  auto_insert_metric_name: false
  monitor: val/FDE_6s          # best model = lowest 6 s final displacement error on val
  mode: min
  save_last: true              # last.ckpt, for ckpt_path=last
  save_top_k: 1
lr_monitor:
  _target_: lightning.pytorch.callbacks.LearningRateMonitor
  logging_interval: step
progress:
  _target_: lightning.pytorch.callbacks.TQDMProgressBar
  refresh_rate: 10             # batches between progress-bar updates
