# @package _global_
# A tiny world and a tiny model, for tests and smoke runs (seconds on a CPU).
world: {scenes: 6, grid: [4, 3], density: 12.0}   # a small town, few vehicles (data=synthetic)
data:
  batch_size: 32
  eval_batch_size: 64
  process_workers: 1
model:
  d_model: 32
  encoder_layers: 1
  decoder_layers: 1
  heads: 2
  ff_dim: 64
  fusion_dim: 64
trainer:
  max_epochs: 1
  limit_train_batches: 3
  limit_val_batches: 2
  limit_test_batches: 2
  log_every_n_steps: 1
