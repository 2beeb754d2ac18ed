# @package _global_
# The stopping rule every learned method shares (docs/training-budget.md), as Trajectron++'s runs stop
# (python -m mtpp.baselines.trajectron train --val-every 100 --patience 5 --min-delta 0.005 --min-iters 800
# --max-minutes 90): validate every 100 steps on the validation split; stop after 5 validations in a row without a
# 0.5 % relative gain in val FDE@6s, not before step 800, or at 90 minutes of training, whichever comes first.
# With experiment=tables's sizes: experiment=tables_budget.
callbacks:
  early_stopping:
    _target_: mtpp.callbacks.PlateauStopping
    monitor: val/FDE_6s        # the metric the best checkpoint is chosen by (callbacks.model_checkpoint)
    mode: min
    patience: 5                # validations in a row without a gain that end the training
    min_delta: 0.005           # relative: a gain counts when val FDE@6s < best * (1 - 0.005)
    min_steps: 800             # optimizer steps before a plateau may stop the run (the cap is not held back)
trainer:
  max_epochs: -1               # no epoch limit: the plateau or the cap ends the run
  max_time: "00:01:30:00"      # wall-clock cap on training, DD:HH:MM:SS (validations included, setup not)
  val_check_interval: 100      # optimizer steps between validations (and last.ckpt refreshes, below)
  check_val_every_n_epoch: null  # count the steps across epochs
