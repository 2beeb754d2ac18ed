"""The one internal scene model: every source yields these, and no later stage imports a source."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Final

import numpy as np

NUSC_DT: Final[float] = 0.5  # s, the nuScenes keyframe period (2 Hz)


@dataclass
class Track:
    """One agent on the scene's timeline."""

    xy: np.ndarray  # (T, 2) float64, global metres
    valid: np.ndarray  # (T,) bool
    heading: np.ndarray  # (T,) float64 radians CCW from +x; NaN where unknown
    category: str  # nuScenes category name, e.g. "vehicle.car"

    @property
    def is_vehicle(self) -> bool:
        return self.category.startswith("vehicle.")


@dataclass
class LaneGraph:
    """Lane centrelines (lanes and lane connectors alike) and their connectivity."""

    centerlines: dict[str, np.ndarray]  # id -> (N, 2) float64, ordered in the direction of travel
    successors: dict[str, list[str]] = field(default_factory=dict)
    predecessors: dict[str, list[str]] = field(default_factory=dict)
    polygons: dict[str, object] | None = None  # optional id -> shapely Polygon

    def __len__(self) -> int:
        return len(self.centerlines)


@dataclass
class Scene:
    """One scene: tracks on a common keyframe timeline, plus its map."""

    name: str
    map_name: str
    dt: float  # s between keyframes (0.5 for nuScenes)
    timestamps: np.ndarray  # (T,) float64 seconds
    tracks: dict[str, Track]  # keyed by the source's agent id (instance token / track id)
    lanes: LaneGraph
    drivable: object | None = None  # shapely (Multi)Polygon of the drivable area, or None if unknown

    @property
    def num_steps(self) -> int:
        return len(self.timestamps)
