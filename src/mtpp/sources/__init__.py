"""Data sources: adapters from raw datasets (nuScenes devkit, ScenarioNet, the synthetic world) to the
internal `mtpp.data.scene.Scene` model, each satisfying `Source` (mtpp.sources.base)."""

from mtpp.sources.base import Source
from mtpp.sources.nusc import NuScenesSource
from mtpp.sources.scenarionet import ScenarioNetSource

__all__ = ["Source", "NuScenesSource", "ScenarioNetSource"]
