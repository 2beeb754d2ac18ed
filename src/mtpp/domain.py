"""What every stage shares: the one internal scene model (`Scene`, its `Track`s and `LaneGraph`) and the
`Source` protocol. Every source yields Scenes, and no later stage imports a source.

Also the two integrity rules the sources share, stated once:
- Timeline (`timeline_slots`): keyframe timestamps are placed on the source's regular grid of `dt`. A step of
  about k * dt (k >= 2) leaves k - 1 empty slots (no agent is valid there, so no sample spans the gap); a step
  of less than dt / 2 is a keyframe off the grid and is dropped; a jump of more than `MAX_GAP_STEPS` slots
  (a spliced-in sample of another scene, a second recording) cuts the timeline, and only the longest
  contiguous part is kept. Every case is counted in `Scene.counts`.
- Headings (`fill_headings`): an invalid heading (NaN, or an all-zero / non-finite quaternion in nuScenes) at a
  valid step is replaced by the direction of the agent's own PAST displacement: from the latest earlier
  position at least `HEADING_MIN_DISPLACEMENT_M` away (causal: never a later position). Where there is none it
  stays NaN (unknown). Both are counted.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Final, Protocol, runtime_checkable

import numpy as np

NUSC_DT: Final[float] = 0.5  # s, the nuScenes keyframe period (2 Hz)
MAX_GAP_STEPS: Final[int] = 20  # slots (10 s at 2 Hz): a longer jump cuts the timeline
HEADING_MIN_DISPLACEMENT_M: Final[float] = 2.0  # m, shortest past displacement a fallback heading is taken from
EGO_CATEGORY: Final[str] = "vehicle.ego"  # the recording vehicle, kept as a track by sources that have it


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

    @property
    def is_other_vehicle(self) -> bool:
        """A vehicle that is not the ego: the agents predicted, scored and counted."""
        return self.is_vehicle and self.category != EGO_CATEGORY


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
    counts: dict[str, int] = field(default_factory=dict)  # source-level repairs (gaps, headings), for the report

    @property
    def num_steps(self) -> int:
        return len(self.timestamps)


@runtime_checkable
class Source(Protocol):
    """What a data source is: the one small interface every adapter (nuScenes devkit, ScenarioNet, the synthetic
    world) gives the rest of the pipeline, which sees nothing but `Scene` objects. A source is built from its Hydra
    config (`conf/data/<name>.yaml: source:`) and then only iterated.

    - The constructor checks what it can without reading every record (the folder and its tables exist, ...) and
      raises `mtpp.errors.DataError` naming the file or folder at fault.
    - `scenes()` yields every `Scene` in a fixed order, each with its lanes in the same world frame as its
      tracks. A record that cannot be read raises `DataError` naming the file and record; a record that is
      merely unusable for prediction (a track too short, an unknown category) is not an error.
    - Optionally, `__len__` gives the number of scenes `scenes()` yields (a progress total; `collections.abc
      .Sized`), and the class's static `input_files(**config)` returns `(base folder, files read)`, or None while
      they do not exist yet, so the cache can tell when its inputs changed.
    """

    def scenes(self) -> Iterator[Scene]: ...


def timeline_slots(ts: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray, Counter]:
    """Sorted timestamps (K,) s -> (kept (K,) bool, slot (K,) int64 of each kept one on the dt grid, counts).

    Clean data (every step within [0.5, 1.5) dt) gives kept all true and slot = arange(K)."""
    ts = np.asarray(ts, dtype=np.float64)
    counts: Counter = Counter()
    K = len(ts)
    kept = np.ones(K, dtype=bool)
    slot = np.zeros(K, dtype=np.int64)
    segment = np.zeros(K, dtype=np.int64)  # contiguous part each keyframe belongs to
    last = 0  # index of the last kept keyframe
    for k in range(1, K):
        steps = int(np.floor((ts[k] - ts[last]) / dt + 0.5))  # whole dt steps since the last kept keyframe
        if steps < 1:
            kept[k] = False
            counts["keyframes_off_rate"] += 1
            continue
        if steps > MAX_GAP_STEPS:
            counts["timeline_cuts"] += 1
            segment[k], slot[k] = segment[last] + 1, 0
        else:
            if steps > 1:
                counts["timeline_gaps"] += 1
                counts["keyframes_missing"] += steps - 1
            segment[k], slot[k] = segment[last], slot[last] + steps
        last = k
    if counts["timeline_cuts"]:
        sizes = np.bincount(segment[kept])
        best = int(np.argmax(sizes))
        cut = kept & (segment != best)
        counts["keyframes_dropped_at_cut"] += int(cut.sum())
        kept &= segment == best
    slot = slot - slot[kept].min() if kept.any() else slot
    return kept, slot, counts


def regular_timestamps(ts: np.ndarray, kept: np.ndarray, slot: np.ndarray, dt: float) -> np.ndarray:
    """(T,) s relative to the first kept keyframe: the real timestamps at filled slots, t0 + slot * dt at empty ones."""
    ts, slot = np.asarray(ts, np.float64)[kept], slot[kept]
    out = ts[0] + np.arange(int(slot.max()) + 1) * dt
    out[slot] = ts
    return out - ts[0]


def fill_headings(xy: np.ndarray, valid: np.ndarray, heading: np.ndarray, bad: np.ndarray) -> tuple[int, int]:
    """Replace, in place, heading[k] where `bad[k]` (and valid) by the past displacement direction (module rules).

    xy (T, 2), valid (T,), heading (T,), bad (T,) bool. Returns (filled, left unknown)."""
    filled = unknown = 0
    ok = valid & np.isfinite(xy).all(1)
    for k in np.flatnonzero(bad & valid):
        heading[k] = np.nan
        if not ok[k]:
            unknown += 1
            continue
        past = np.flatnonzero(ok[:k])[::-1]  # earlier usable positions, latest first
        d = xy[k] - xy[past] if len(past) else np.zeros((0, 2))
        far = np.flatnonzero(np.hypot(d[:, 0], d[:, 1]) >= HEADING_MIN_DISPLACEMENT_M)
        if len(far):
            heading[k] = float(np.arctan2(d[far[0], 1], d[far[0], 0]))
            filled += 1
        else:
            unknown += 1
    return filled, unknown
