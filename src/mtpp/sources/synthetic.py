"""`data=synthetic`: generate the nuScenes-format world on first use (keyed by its parameters), read it with the devkit."""
from __future__ import annotations

from pathlib import Path

from mtpp.sources.nusc import NuScenesSource
from mtpp.sources.world import ensure_world


def SyntheticSource(root: str, version: str = "v1.0-trainval", world: dict | None = None, **source_kwargs) -> NuScenesSource:
    """Ensure the world described by `world` exists under `root` and return the devkit source over it."""
    dataroot = ensure_world(Path(root), version=version, **(world or {}))
    return NuScenesSource(str(dataroot), version=version, **source_kwargs)
