# @package _global_
# Reduced runs for `python -m mtpp.report --run-missing --experiment tables` on 2 CPU cores (~2-3 min per run):
# the CPU-sized model of experiment=quick, 10k training samples, 5 epochs. Paper-sized runs need a GPU.
model:
  d_model: 64
  encoder_layers: 2
  decoder_layers: 2
  heads: 4
  ff_dim: 256
data:
  max_train_samples: 10000
  max_eval_samples: 2000
trainer:
  max_epochs: 5
