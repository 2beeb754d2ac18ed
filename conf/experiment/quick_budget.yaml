# @package _global_
# The main job's CPU-sized network and samples (experiment=quick) under the shared stopping rule of
# experiment=budget (docs/training-budget.md): a plateau of val FDE@6s or 90 minutes of training, as Trajectron++'s
# run on the same training samples (make results' equal-budget steps).
defaults:
  - quick
  - budget
