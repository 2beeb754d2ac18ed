# MTPP without map: motion history only (the paper's 'basic transformer'). Knobs: conf/model/_mtpp.yaml.
defaults:
  - _mtpp
  - _self_
map_encoder: none
