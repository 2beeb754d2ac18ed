# ScenarioNet pickles (e.g. nuScenes converted by ScenarioNet): `data=scenarionet data.dataroot=/path`.
defaults:
  - _datamodule
  - _self_
dataroot: ???                        # required: a folder searched recursively for scenario *.pkl
source:
  _target_: mtpp.sources.scenarionet.ScenarioNetSource
  root: ${data.dataroot}
