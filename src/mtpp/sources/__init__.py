"""Data sources: adapters from raw datasets (nuScenes devkit, ScenarioNet, the synthetic world) to the
internal `mtpp.data.scene.Scene` model."""
from mtpp.sources.nusc import NuScenesSource

__all__ = ["NuScenesSource", "ScenarioNetSource"]

try:  # written in parallel; keep the package importable until it lands
    from mtpp.sources.scenarionet import ScenarioNetSource
except ImportError:  # pragma: no cover
    ScenarioNetSource = None  # type: ignore[assignment,misc]
