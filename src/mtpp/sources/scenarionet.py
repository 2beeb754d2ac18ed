"""ScenarioNet adapter: reads ScenarioNet scenario pickles (e.g. converted nuScenes) into `Scene`s.

Rules, stated once:
- Time: the converter writes nuScenes at 10 Hz, linearly interpolated from the 2 Hz keyframes, so
  every `stride`-th step from index 0 is an original annotation, stride = round(0.5 s / sample_rate).
  Only those steps are kept; timestamps are `metadata.ts[::stride]` made relative to the first one.
- Trust: pickles can run code when loaded, so they are read with `SafeUnpickler`, which builds only plain
  builtins (dict, list, str, numbers, ...) and numpy arrays, dtypes and scalars. Anything else (a class, a
  function such as `os.system` behind a `__reduce__`) is refused with a `DataError` naming the file and the
  type, before any of it runs. Still, only read ScenarioNet data from a source you trust.
- Timeline: `metadata.ts` is checked against `sample_rate` (`mtpp.domain.timeline_slots`): missing steps
  become invalid steps, off-rate steps are dropped, a jump of more than 10 s cuts the timeline (the longest
  part is kept); counted in `Scene.counts` and warned about.
- Headings: a NaN/inf heading at a valid step is replaced by the past displacement direction
  (`mtpp.domain.fill_headings`), counted and warned about.
- Tracks: every object becomes a `Track` (cones and barriers too; later stages filter on category).
  Positions/headings at invalid steps are set to NaN (the pickle stores zeros there). Tracks with no
  valid keyframe are dropped. The category is the nuScenes name in `tracks[id].metadata.type`, else the
  ScenarioNet type mapped through `SCENARIONET_TYPE_TO_CATEGORY` ("unknown" for the rest). The ego
  (`metadata.sdc_id`, "ego" for nuScenes) is kept as category "vehicle.ego" so that callers can tell it
  apart (nuScenes prediction excludes it) while `Track.is_vehicle` stays true.
- Lanes: `map_features` entries whose type starts with "LANE" and have a `polyline`; consecutive
  duplicate points are dropped. Lanes with fewer than 2 distinct finite points stay in the graph without
  links (and out of the drivable area), so the lane stage counts them as `lanes_unusable`. Connectivity
  comes from `exit_lanes`/`entry_lanes` when any lane carries them, else it is rebuilt: lane B
  succeeds lane A when B's first point lies within `connect_tol_m` of A's last point (KD-tree) and
  their directions there differ by less than `connect_max_angle_deg`.
- Drivable area: the union (shapely.union_all) of each lane's `polygon` where it has one, and of its
  centreline buffered to `FALLBACK_LANE_WIDTH_M` where it has not (nuScenes lane connectors carry no
  polygon in this export). The export has no nuScenes drivable_area layer, so parking lots etc. are
  missing.
- Scenes: a scene id (`metadata.scenario_id`, else `id`, else the file name) read from two files (a copy in a
  subfolder) is refused with a `DataError` naming both, before its samples are counted twice.
- Files: a pickle that is not a dict with any of `tracks`/`map_features`/`metadata` (for example
  dataset_summary.pkl, dataset_mapping.pkl) is another format: it is skipped with a warning and recorded in
  `source.skipped`. A pickle that has some
  of those keys but misses one, has a malformed entry, or cannot be unpickled at all (truncated,
  corrupt) is a broken scenario: `DataError` naming the file and key.
"""

from __future__ import annotations

import logging
import pickle
from collections import Counter
from collections.abc import Iterator
from pathlib import Path
from typing import Any, Final

import numpy as np
import shapely
from scipy.spatial import cKDTree

from mtpp.domain import (
    EGO_CATEGORY,
    NUSC_DT,
    LaneGraph,
    Scene,
    Track,
    fill_headings,
    regular_timestamps,
    timeline_slots,
)
from mtpp.errors import DataError

log = logging.getLogger(__name__)

SCENARIO_KEYS: Final[tuple[str, ...]] = ("tracks", "map_features", "metadata")
FALLBACK_LANE_WIDTH_M: Final[float] = 3.5  # m, width of a buffered centreline without polygon
SCENARIONET_TYPE_TO_CATEGORY: Final[dict[str, str]] = {
    "VEHICLE": "vehicle.car",
    "PEDESTRIAN": "human.pedestrian.adult",
    "CYCLIST": "vehicle.bicycle",
    "TRAFFIC_CONE": "movable_object.trafficcone",
    "TRAFFIC_BARRIER": "movable_object.barrier",
}

# (module, name) pairs a scenario pickle may reference: plain containers and numpy arrays/dtypes/scalars
# (numpy 1 writes numpy.core.*, numpy 2 numpy._core.*).
SAFE_GLOBALS: Final[frozenset[tuple[str, str]]] = frozenset(
    [
        ("builtins", n)
        for n in (
            "dict",
            "list",
            "tuple",
            "set",
            "frozenset",
            "str",
            "bytes",
            "bytearray",
            "int",
            "float",
            "complex",
            "bool",
            "slice",
            "range",
        )
    ]
    + [("collections", "OrderedDict"), ("collections", "defaultdict"), ("numpy", "ndarray"), ("numpy", "dtype")]
    + [
        (f"numpy.{core}.{mod}", n)
        for core in ("core", "_core")
        for mod, n in (("multiarray", "_reconstruct"), ("multiarray", "scalar"), ("numeric", "_frombuffer"))
    ]
)


class UnsafePickleError(pickle.UnpicklingError):
    """A pickle references a type outside SAFE_GLOBALS."""


class SafeUnpickler(pickle.Unpickler):
    """Unpickler that resolves only SAFE_GLOBALS; anything else raises UnsafePickleError before it is built."""

    def find_class(self, module: str, name: str):
        if (module, name) in SAFE_GLOBALS:
            return super().find_class(module, name)
        raise UnsafePickleError(f"{module}.{name}")


def safe_load(path: Path) -> Any:
    """Unpickle one file with SafeUnpickler; DataError naming the file (and the refused type)."""
    try:
        with path.open("rb") as f:
            return SafeUnpickler(f).load()
    except UnsafePickleError as exc:
        raise DataError(
            f"{path}: refusing to unpickle type '{exc}' (a ScenarioNet scenario holds only builtins and "
            f"numpy arrays; a pickle can run code, so only plain data is loaded)"
        ) from None
    except OSError as exc:
        raise DataError(f"{path}: cannot read ({exc.strerror or exc})") from exc
    except Exception as exc:  # truncated or corrupt: a scenario we cannot read
        raise DataError(f"{path}: cannot unpickle ({type(exc).__name__}: {exc})") from exc


class ScenarioNetSource:
    """All ScenarioNet scenario pickles (`*.pkl`, recursive) under `root`, sorted by file name."""

    def __init__(
        self,
        root: str | Path,
        keyframe_stride: int | None = None,  # steps kept: None = round(0.5 s / sample_rate)
        *,
        connect_tol_m: float = 0.5,  # m, end-to-start distance that links two lanes
        connect_max_angle_deg: float = 90.0,  # deg, largest direction change at a link
    ) -> None:
        self.root = Path(root)
        if self.root.exists() and not self.root.is_dir():
            raise DataError(f"ScenarioNet root {self.root} is a file, not a folder of scenario pickles")
        if not self.root.is_dir():
            raise DataError(f"ScenarioNet root {self.root} does not exist")
        if keyframe_stride is not None and keyframe_stride < 1:
            raise ValueError(f"keyframe_stride must be >= 1, got {keyframe_stride}")
        self.keyframe_stride = keyframe_stride
        self.connect_tol_m = connect_tol_m
        self.connect_max_angle_deg = connect_max_angle_deg
        self.paths: list[Path] = sorted(self.root.rglob("*.pkl"), key=lambda p: (p.name, str(p)))
        if not self.paths:
            raise DataError(f"no ScenarioNet scenario pickles under {self.root}")
        self.skipped: list[tuple[Path, str]] = []  # (file, reason) of pickles that are not scenarios

    @staticmethod
    def input_files(root: str | Path, **_ignored) -> tuple[Path, list[Path]]:
        """(root, every `*.pkl` under it): the files this source reads, for the cache's input fingerprint."""
        return Path(root), sorted(Path(root).rglob("*.pkl"))

    def scenes(self) -> Iterator[Scene]:
        """Yield one `Scene` per scenario pickle; raises DataError if none of the pickles is one."""
        self.skipped = []
        yielded, first_file = 0, {}  # scene name -> the file it was read from
        for path in self.paths:
            scene = self.load(path)
            if scene is not None:
                if scene.name in first_file:
                    raise DataError(
                        f"{path}: scene {scene.name!r} is also in {first_file[scene.name]} (a copy?); every scene "
                        "must be read once, so keep one of the files"
                    )
                first_file[scene.name] = path
                yielded += 1
                yield scene
        if yielded == 0:
            raise DataError(
                f"no ScenarioNet scenario pickles under {self.root} ({len(self.skipped)} other pickles skipped)"
            )

    def load(self, path: str | Path) -> Scene | None:
        """One file as a Scene; None (and an entry in `skipped`) if it is not a scenario pickle."""
        path = Path(path)
        data = safe_load(path)
        if not isinstance(data, dict):
            return self._skip(path, f"holds a {type(data).__name__}, not a scenario dict")
        present = [k for k in SCENARIO_KEYS if k in data]
        if not present:
            return self._skip(path, f"dict without any of the keys {list(SCENARIO_KEYS)}")
        missing = [k for k in SCENARIO_KEYS if k not in data]
        if missing:
            raise DataError(f"{path}: scenario pickle misses key '{missing[0]}' (has {present})")
        return scene_from_scenario(
            data,
            path=path,
            keyframe_stride=self.keyframe_stride,
            connect_tol_m=self.connect_tol_m,
            connect_max_angle_deg=self.connect_max_angle_deg,
        )

    def _skip(self, path: Path, reason: str) -> None:
        log.warning("skipping %s: %s", path, reason)
        self.skipped.append((path, reason))
        return None


def _get(d: Any, key: str, path: Path, where: str) -> Any:
    if not isinstance(d, dict) or key not in d:
        raise DataError(f"{path}: scenario misses key '{where}{key}'")
    return d[key]


def scene_from_scenario(
    data: dict,
    path: Path,
    keyframe_stride: int | None = None,
    connect_tol_m: float = 0.5,
    connect_max_angle_deg: float = 90.0,
) -> Scene:
    """Convert one loaded ScenarioNet scenario dict into a Scene (see the module rules)."""
    meta = _get(data, "metadata", path, "")
    try:
        sample_rate = float(_get(meta, "sample_rate", path, "metadata."))  # s per step
    except (TypeError, ValueError) as exc:
        raise DataError(f"{path}: malformed 'metadata.sample_rate': {exc}") from exc
    if not sample_rate > 0:
        raise DataError(f"{path}: 'metadata.sample_rate' must be > 0 s, got {sample_rate}")
    stride = keyframe_stride if keyframe_stride is not None else max(1, round(NUSC_DT / sample_rate))
    dt = stride * sample_rate  # s between kept steps
    sdc_id = str(meta.get("sdc_id", "ego"))
    raw_tracks = _get(data, "tracks", path, "")
    if not isinstance(raw_tracks, dict):
        raise DataError(f"{path}: 'tracks' is a {type(raw_tracks).__name__}, not a dict")
    states = {tid: _state(rec, tid, path) for tid, rec in raw_tracks.items()}  # tid -> (pos, valid, heading)
    lengths = {len(v[0]) for v in states.values()}
    if len(lengths) > 1:
        tid = next(t for t, v in states.items() if len(v[0]) != len(next(iter(states.values()))[0]))
        raise DataError(
            f"{path}: 'tracks.{tid}.state.position' has {len(states[tid][0])} steps, other tracks "
            f"{len(next(iter(states.values()))[0])}"
        )
    num_raw = lengths.pop() if lengths else None

    counts: Counter = Counter()
    ts_raw = meta.get("ts")
    if ts_raw is not None and len(ts_raw) > 0:
        try:
            ts_raw = np.asarray(ts_raw, dtype=np.float64).reshape(-1)  # (R,) s
        except (TypeError, ValueError) as exc:
            raise DataError(f"{path}: malformed 'metadata.ts': {exc}") from exc
        if num_raw is not None and len(ts_raw) != num_raw:
            raise DataError(f"{path}: 'metadata.ts' has {len(ts_raw)} steps, tracks have {num_raw}")
        if not np.isfinite(ts_raw).all() or np.any(np.diff(ts_raw) <= 0):
            raise DataError(f"{path}: 'metadata.ts' must be finite and increasing")
        kept, slots, counts = timeline_slots(ts_raw, sample_rate)
        if counts:
            log.warning(
                "%s: 'metadata.ts' does not follow sample_rate %.3g s (%s); windows never span a gap",
                path,
                sample_rate,
                dict(counts),
            )
        ts = regular_timestamps(ts_raw, kept, slots, sample_rate)[::stride]  # (T,) s
        slots = slots[kept]
    else:
        kept = slots = None
        ts = np.arange(0 if num_raw is None else len(range(0, num_raw, stride))) * dt

    tracks: dict[str, Track] = {}
    for tid, (pos, valid, heading) in states.items():
        if kept is not None:  # onto the regular grid of raw steps, invalid at missing ones
            grid = int(slots.max()) + 1
            p, v, h = np.zeros((grid, pos.shape[1])), np.zeros(grid, bool), np.zeros(grid)
            p[slots], v[slots], h[slots] = pos[kept], valid[kept], heading[kept]
            pos, valid, heading = p, v, h
        xy = pos[::stride, :2].copy()  # (T, 2) m
        v = valid[::stride].copy()  # (T,)
        hd = heading[::stride].copy()  # (T,) rad
        if not v.any():
            continue
        xy[~v] = np.nan
        hd[~v] = np.nan
        bad = v & ~np.isfinite(hd)
        if bad.any():
            filled, unknown = fill_headings(xy, v, hd, bad)
            counts["headings_invalid"] += int(bad.sum())
            counts["headings_from_displacement"] += filled
            counts["headings_unknown"] += unknown
        tracks[str(tid)] = Track(xy=xy, valid=v, heading=hd, category=_category(str(tid), raw_tracks[tid], sdc_id))
    if counts["headings_invalid"]:
        log.warning(
            "%s: %d of %d keyframe headings are NaN/inf; %d taken from the past displacement, %d left unknown",
            path,
            counts["headings_invalid"],
            sum(int(t.valid.sum()) for t in tracks.values()),
            counts["headings_from_displacement"],
            counts["headings_unknown"],
        )

    lanes = _lane_graph(_get(data, "map_features", path, ""), path, connect_tol_m, connect_max_angle_deg)
    return Scene(
        name=str(meta.get("scenario_id") or data.get("id") or path.stem),
        map_name=str(meta.get("map") or "unknown"),
        dt=dt,
        timestamps=ts,
        tracks=tracks,
        lanes=lanes,
        drivable=_drivable(lanes),
        counts={k: int(v) for k, v in counts.items() if v},
    )


def _state(rec: Any, tid: Any, path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(position (R, >=2), valid (R,) bool, heading (R,)) of one raw track, checked."""
    state = _get(rec, "state", path, f"tracks.{tid}.")
    where = f"tracks.{tid}.state."
    try:
        pos = np.asarray(_get(state, "position", path, where), dtype=np.float64)
        valid = np.asarray(_get(state, "valid", path, where)).astype(bool).reshape(-1)
        heading = np.asarray(_get(state, "heading", path, where), dtype=np.float64).reshape(-1)
    except (TypeError, ValueError) as exc:
        raise DataError(f"{path}: malformed '{where}': {exc}") from exc
    if pos.ndim != 2 or pos.shape[1] < 2 or len(valid) != len(pos) or len(heading) != len(pos):
        raise DataError(
            f"{path}: '{where}' shapes disagree: position {pos.shape}, valid {valid.shape}, heading {heading.shape}"
        )
    return pos, valid, heading


def _category(tid: str, rec: dict, sdc_id: str) -> str:
    if tid == sdc_id:
        return EGO_CATEGORY
    name = (rec.get("metadata") or {}).get("type")
    if isinstance(name, str) and "." in name:
        return name
    return SCENARIONET_TYPE_TO_CATEGORY.get(str(rec.get("type", "")), "unknown")


def _lane_graph(features: dict, path: Path, tol_m: float, max_angle_deg: float) -> LaneGraph:
    centerlines: dict[str, np.ndarray] = {}
    polygons: dict[str, object] = {}
    exits: dict[str, list[str]] = {}
    entries: dict[str, list[str]] = {}
    degenerate: dict[str, np.ndarray] = {}  # unusable centrelines, no links
    has_links = False
    if not isinstance(features, dict):
        raise DataError(f"{path}: 'map_features' is a {type(features).__name__}, not a dict")
    for fid, feat in features.items():
        if not isinstance(feat, dict) or not str(feat.get("type", "")).startswith("LANE"):
            continue
        if "polyline" not in feat:
            continue
        lid = str(fid)
        try:
            line = np.asarray(feat["polyline"], dtype=np.float64)[:, :2]  # (N, 2) m
        except (TypeError, ValueError, IndexError) as exc:
            raise DataError(f"{path}: malformed 'map_features.{lid}.polyline': {exc}") from exc
        keep = np.ones(len(line), dtype=bool)
        keep[1:] = np.any(np.diff(line, axis=0) != 0.0, axis=1)
        line = line[keep]
        if len(line) < 2 or not np.isfinite(line).all():
            log.debug("%s: lane %s has fewer than 2 distinct finite points, unusable", path, lid)
            degenerate[lid] = line
            continue
        centerlines[lid] = line
        if feat.get("polygon") is not None and len(feat["polygon"]) >= 3:
            poly = shapely.Polygon(np.asarray(feat["polygon"], dtype=np.float64)[:, :2])
            polygons[lid] = poly if poly.is_valid else shapely.make_valid(poly)
        if "exit_lanes" in feat or "entry_lanes" in feat:
            has_links = True
            exits[lid] = [str(x) for x in feat.get("exit_lanes", [])]
            entries[lid] = [str(x) for x in feat.get("entry_lanes", [])]

    if has_links:
        succ = {lid: [s for s in exits.get(lid, []) if s in centerlines] for lid in centerlines}
        pred = {lid: [p for p in entries.get(lid, []) if p in centerlines] for lid in centerlines}
        for lid in centerlines:  # make the two directions agree
            for s in succ[lid]:
                if lid not in pred[s]:
                    pred[s].append(lid)
            for p in pred[lid]:
                if lid not in succ[p]:
                    succ[p].append(lid)
    else:
        succ, pred = connect_lanes(centerlines, tol_m, max_angle_deg)
    for lid, line in degenerate.items():
        centerlines[lid], succ[lid], pred[lid] = line, [], []
    return LaneGraph(centerlines=centerlines, successors=succ, predecessors=pred, polygons=polygons or None)


def connect_lanes(
    centerlines: dict[str, np.ndarray], tol_m: float = 0.5, max_angle_deg: float = 90.0
) -> tuple[dict[str, list[str]], dict[str, list[str]]]:
    """Rebuild (successors, predecessors): B follows A when B starts within tol_m of A's end."""
    ids = list(centerlines)
    succ: dict[str, list[str]] = {lid: [] for lid in ids}
    pred: dict[str, list[str]] = {lid: [] for lid in ids}
    if not ids:
        return succ, pred
    lines = [centerlines[i] for i in ids]
    ends = np.stack([ln[-1] for ln in lines])  # (L, 2) m
    starts = np.stack([ln[0] for ln in lines])  # (L, 2) m
    end_dir = np.stack([ln[-1] - ln[-2] for ln in lines])  # (L, 2) direction of travel at the end
    start_dir = np.stack([ln[1] - ln[0] for ln in lines])  # (L, 2) direction at the start
    end_dir /= np.linalg.norm(end_dir, axis=1, keepdims=True)
    start_dir /= np.linalg.norm(start_dir, axis=1, keepdims=True)
    pairs = cKDTree(ends).query_ball_tree(cKDTree(starts), r=tol_m)  # pairs[a] = starts near a's end
    a_idx = np.array([a for a, bs in enumerate(pairs) for _ in bs], dtype=np.int64)
    b_idx = np.array([b for bs in pairs for b in bs], dtype=np.int64)
    if len(a_idx) == 0:
        return succ, pred
    cos = np.sum(end_dir[a_idx] * start_dir[b_idx], axis=1)
    ok = (a_idx != b_idx) & (cos > np.cos(np.deg2rad(max_angle_deg)))
    for a, b in zip(a_idx[ok], b_idx[ok]):
        succ[ids[a]].append(ids[b])
        pred[ids[b]].append(ids[a])
    return succ, pred


def _drivable(lanes: LaneGraph) -> object | None:
    """Union of lane polygons, with buffered centrelines for lanes without polygon."""
    polys = lanes.polygons or {}
    parts = [
        polys[lid] if lid in polys else shapely.buffer(shapely.LineString(line), FALLBACK_LANE_WIDTH_M / 2)
        for lid, line in lanes.centerlines.items()
        if lid in polys or (len(line) >= 2 and np.isfinite(line).all())
    ]
    if not parts:
        return None
    return shapely.union_all(parts)
