# Where things go. Relative paths are relative to the directory train.py was started from.
root_dir: ${oc.env:MTPP_ROOT,.}          # project root (override with MTPP_ROOT)
data_dir: ${paths.root_dir}/data         # generated worlds and processed caches
cache_dir: ${paths.data_dir}/cache       # processed-sample caches, one folder per config hash
output_dir: ${hydra:runtime.output_dir}  # this run's folder (checkpoints, logs, metrics.json)
