# @package _global_
# Shared by every sweep (not a sweep itself): run folders named <job num>_<the swept values only>.
# Paths, data roots, debug/logger choices and the sweep's own name stay out of the folder names.
hydra:
  job:
    config:
      override_dirname:
        kv_sep: "="
        item_sep: ","
        exclude_keys: [sweep, experiment, debug, logger, trainer, paths.data_dir, paths.root_dir,
                       paths.cache_dir, data.dataroot, hydra.sweep.dir, ckpt_path, seed, test,
                       trainer.max_epochs, trainer.accelerator, trainer.devices, trainer.limit_train_batches,
                       trainer.limit_val_batches, trainer.limit_test_batches, baseline_rows,
                       callbacks.model_checkpoint]
