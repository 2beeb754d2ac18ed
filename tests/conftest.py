"""Shared fixtures: one tiny synthetic nuScenes-format world per test session."""
from pathlib import Path

import pytest

TINY_WORLD = dict(scenes=3, seed=1, grid=(4, 3), missing_connectors=0.1)


@pytest.fixture(scope="session")
def tiny_world(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Dataroot of a 3-scene world on boston-seaport and singapore-onenorth (v1.0-trainval)."""
    from mtpp.sources.world import ensure_world

    return ensure_world(tmp_path_factory.mktemp("worlds"), **TINY_WORLD)
