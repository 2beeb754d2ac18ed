# @package _global_
# Overfit a few batches: the loss must go towards zero, else something is broken.
trainer:
  overfit_batches: 4
  max_epochs: 50
data:
  rotation: false
  turn_upsampling: 1
