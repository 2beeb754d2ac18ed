# Shared by every data source: the DataModule's knobs (mtpp.data.datamodule.MTPPDataModule).
_target_: mtpp.data.datamodule.MTPPDataModule
_recursive_: false
defaults:
  - _process@process                 # the paper's pre-processing knobs (conf/data/_process.yaml)
cache_dir: ${paths.cache_dir}
split:
  kind: random                       # random (paper 8:1:1 by scene) | challenge (official nuScenes lists) | scenes
  ratios: [0.8, 0.1, 0.1]            # train : val : test, by scene (kind=random)
  seed: 0                            # scene shuffle seed (kind=random)
  test: []                           # kind=scenes: the test scenes by name; train = every scene not in test or val
  val: null                          # kind=scenes: val scene names, "train" (validate on the training scenes) or "fewest" (the other scene with the fewest samples)
batch_size: 256                      # samples per training batch (paper)
eval_batch_size: 512                 # samples per val/test batch
num_workers: null                    # DataLoader workers: null = auto (0 without a GPU; else CPUs per GPU - 1, <= 8)
pin_memory: null                     # page-locked batches for host-to-GPU copies: null = auto (when CUDA is available)
process_workers: 2                   # processes for the one-off pre-processing
rotation: true                       # random k*15 deg rotation of training samples (paper, 24x)
turn_upsampling: 6                   # turning training samples drawn this many times as often (1 = off)
scale: null                          # [low, high]: random log-uniform spatial scale of training samples, for speeds
                                     # the data lacks (beyond the paper; null = off)
mirror: 0.0                          # probability of a mirrored training sample (y -> -y, left/right lanes swapped):
                                     # left-hand traffic from a right-hand world (beyond the paper; 0 = off)
max_train_samples: null              # cap per split, for quick runs (null = all)
max_eval_samples: null
seed: ${oc.select:seed,0}              # training shuffle and rotation draws (mtpp.data.sampler); the run's seed
