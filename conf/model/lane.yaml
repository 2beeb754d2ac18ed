# MTPP with the 3 candidate lanes (1D CNN lane encoder, one path per lane). Knobs: conf/model/_mtpp.yaml.
defaults:
  - _mtpp
  - _self_
map_encoder: lane
