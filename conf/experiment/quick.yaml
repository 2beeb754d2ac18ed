# @package _global_
# The README's main job: a CPU-sized training run on the default synthetic world (about 10 min on 2 cores).
model:
  d_model: 64
  encoder_layers: 2
  decoder_layers: 2
  heads: 4
  ff_dim: 256
data:
  max_train_samples: 20000
  max_eval_samples: 3000
trainer:
  max_epochs: 12
