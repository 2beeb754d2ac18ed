# lightning.Trainer on the CPU. Every key is a Trainer argument.
_target_: lightning.Trainer
default_root_dir: ${paths.output_dir}
accelerator: cpu              # cpu | gpu | auto
devices: 1
use_distributed_sampler: false  # mtpp shards its data per process itself (unpadded val/test; mtpp.data.sampler)
max_epochs: 20                # passes over the (upsampled) training split
max_steps: -1                 # -1 = no step limit
max_time: null                # wall-clock cap on training, DD:HH:MM:SS (null = none; callbacks.timer applies it)
precision: 32-true
gradient_clip_val: 1.0        # global L2 norm clip (0 = off)
log_every_n_steps: 10         # optimizer steps between scalar logs
check_val_every_n_epoch: 1    # null: validate every val_check_interval steps, across epochs (experiment=budget)
val_check_interval: null      # int: optimizer steps between validations; null = once per epoch
limit_train_batches: null     # float fraction or int batches (null = all)
limit_val_batches: null
limit_test_batches: null
deterministic: false          # true: deterministic algorithms (for exact resume checks)
enable_progress_bar: true
num_sanity_val_steps: 0
