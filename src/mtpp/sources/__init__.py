"""Data sources: adapters from raw datasets (nuScenes devkit, ScenarioNet, the synthetic world) to the
internal `mtpp.domain.Scene` model, each satisfying `mtpp.domain.Source`."""

from mtpp.sources.nusc import NuScenesSource
from mtpp.sources.scenarionet import ScenarioNetSource

__all__ = ["NuScenesSource", "ScenarioNetSource"]
