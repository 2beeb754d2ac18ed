# @package _global_
# Fast dev run: one batch of train/val/test through the real Trainer, no checkpoints.
trainer:
  fast_dev_run: true
  enable_checkpointing: false
callbacks:
  model_checkpoint: null
  last_checkpoint: null
  lr_monitor: null             # no logger to monitor with
logger: null
test: false
debug_tracebacks: true
