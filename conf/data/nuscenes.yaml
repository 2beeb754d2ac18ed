# Real nuScenes: `python train.py data=nuscenes data.dataroot=/path/to/nuscenes`
# (the folder with v1.0-trainval/ and maps/expansion/, the map expansion v1.3).
defaults:
  - _datamodule
  - _self_
dataroot: ???                        # required: the nuScenes folder
source:
  _target_: mtpp.sources.NuScenesSource
  dataroot: ${data.dataroot}
  version: v1.0-trainval             # v1.0-trainval | v1.0-mini
