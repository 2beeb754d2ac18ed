# MTPP with the drivable-area raster (2D CNN map encoder). Knobs: conf/model/_mtpp.yaml.
defaults:
  - _mtpp
  - _self_
map_encoder: map
