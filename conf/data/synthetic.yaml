# The embedded default data: a synthetic world in the exact nuScenes on-disk format, read by the devkit.
defaults:
  - _datamodule
  - _self_
dataroot: ${paths.data_dir}/worlds   # generated on first use into <dataroot>/<hash of world params>
source:
  _target_: mtpp.sources.synthetic.SyntheticSource
  root: ${data.dataroot}
  version: v1.0-trainval             # official scene names, so data.split.kind=challenge works too
  world: ${world}                    # generator parameters, from the top-level `world:` ({} = defaults)
