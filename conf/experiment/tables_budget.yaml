# @package _global_
# experiment=tables's runs under the shared stopping rule of experiment=budget (docs/training-budget.md):
# python train.py experiment=tables_budget; beside it, Trajectron++ with the same rule and cap on the same samples.
defaults:
  - tables
  - budget
