"""`data=synthetic`: generate the nuScenes-format world on first use (keyed by its parameters), read it with the
devkit."""

from __future__ import annotations

from pathlib import Path

from mtpp.sources.nusc import NuScenesSource
from mtpp.world import COMPLETE_MARKER, ensure_world, world_folder


class SyntheticSource(NuScenesSource):
    """Ensure the world described by `world` exists under `root`, then read it as a `NuScenesSource`."""

    def __init__(self, root: str, version: str = "v1.0-trainval", world: dict | None = None, **source_kwargs) -> None:
        dataroot = ensure_world(Path(root), version=version, **(world or {}))
        super().__init__(str(dataroot), version=version, **source_kwargs)

    @staticmethod
    def input_files(
        root: str, version: str = "v1.0-trainval", world: dict | None = None, **_ignored
    ) -> tuple[Path, list[Path]] | None:
        """The generated world's files, or None while it is not generated: the world is a pure function of its
        parameters (part of the cache key), so a missing one would be regenerated identically."""
        folder = world_folder(Path(root), version=version, **(world or {}))
        if not (folder / COMPLETE_MARKER).exists():
            return None
        return NuScenesSource.input_files(folder, version)
