"""nuScenes source: reads scenes through the real devkit (`NuScenes` tables, `NuScenesMap` expansion) into
the internal `mtpp.domain.Scene` model. Any malformed input raises a one-line `DataError` naming the file.

Rules, stated once:
- Tables must load with the devkit, hold unique tokens and scene names, and every scene must reference a log.
  When the devkit fails (a dangling token, a missing field, bad JSON), the tables are re-read to name the
  file, record and field at fault.
- A scene's timeline is its `sample` records (by `scene_token`) sorted by timestamp; tracks are built from
  the annotations of those samples by `instance_token`. The `prev`/`next` pointers are not trusted: a
  broken chain only logs a warning.
- The timeline is checked against the 2 Hz keyframe rate (`mtpp.domain.timeline_slots`): missing
  keyframes become empty slots, off-rate keyframes are dropped, a jump of more than 10 s (a sample moved to
  another scene) cuts the timeline; all counted in `Scene.counts` and warned about.
- A non-finite (NaN/inf/null) translation stays `valid` with NaN xy, so the sample stage counts it as
  `points_not_finite`. A NaN/inf or all-zero rotation quaternion is an invalid heading: counted, replaced by
  the past displacement direction (`mtpp.domain.fill_headings`), warned about.
- Lanes whose centreline has fewer than 2 distinct points, or whose `arcline_path_3` list is empty, stay in
  the lane graph without links (placed by their polygon), so the lane stage counts them as `lanes_unusable`.
- Lane and lane-connector polygons (`lane_polygons`, on by default) go into `LaneGraph.polygons`: the lane
  stage's on-lane test (`data.process.on_lane=region`) is "inside a lane polygon". A polygon the devkit
  cannot build is left out (that lane is then tested by its centreline only).
"""

from __future__ import annotations

import json
import logging
import math
import os
from collections import Counter, defaultdict
from collections.abc import Iterator
from pathlib import Path

import numpy as np
from shapely.geometry import box
from shapely.ops import unary_union

from mtpp.domain import NUSC_DT, LaneGraph, Scene, Track, fill_headings, regular_timestamps, timeline_slots
from mtpp.errors import DataError

log = logging.getLogger(__name__)

TABLES = (
    "category",
    "attribute",
    "visibility",
    "instance",
    "sensor",
    "calibrated_sensor",
    "ego_pose",
    "log",
    "scene",
    "sample",
    "sample_data",
    "sample_annotation",
    "map",
)
# (table, field, referenced table): the references the devkit resolves at load or this source relies on.
REFERENCES = (
    ("sample_annotation", "instance_token", "instance"),
    ("instance", "category_token", "category"),
    ("sample_data", "calibrated_sensor_token", "calibrated_sensor"),
    ("calibrated_sensor", "sensor_token", "sensor"),
    ("sample_data", "sample_token", "sample"),
    ("sample_annotation", "sample_token", "sample"),
    ("sample", "scene_token", "scene"),
    ("scene", "log_token", "log"),
)
REQUIRED_FIELDS = {"sample_data": ("is_key_frame",), "sensor": ("modality", "channel"), "map": ("log_tokens",)}
US_PER_S = 1e6  # nuScenes timestamps are microseconds
MAP_MARGIN = 100.0  # m around the scene's tracks for lanes and the drivable area


def _yaw(q: list[float]) -> float:
    """Yaw (rad, CCW from +x) of a [w, x, y, z] quaternion, as nuscenes.eval.common.utils.quaternion_yaw;
    NaN for a quaternion that is no rotation (a NaN/inf/null component, or all zeros)."""
    w, x, y, z = (math.nan if v is None else float(v) for v in q)
    norm = math.sqrt(w * w + x * x + y * y + z * z)
    if not math.isfinite(norm) or norm < 1e-6:
        return math.nan
    if abs(norm - 1.0) > 1e-3:  # not normalised: the devkit's Quaternion normalises too
        w, x, y, z = w / norm, x / norm, y / norm, z / norm
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def _centerline(poses: list[tuple[float, float, float]]) -> np.ndarray:
    """(N, 2) points without repeated junction points / zero-length segments."""
    pts = np.asarray(poses, dtype=np.float64).reshape(-1, 3)[:, :2]
    if len(pts) < 2:
        return pts
    keep = np.r_[True, np.linalg.norm(np.diff(pts, axis=0), axis=1) > 1e-6]
    return pts[keep]


def first_duplicate(records: list[dict]) -> str | None:
    """The first token that occurs twice in a table, or None."""
    seen: set[str] = set()
    for r in records:
        if r["token"] in seen:
            return r["token"]
        seen.add(r["token"])
    return None


class NuScenesSource:
    """Scenes of a nuScenes dataroot (real or the synthetic world), optionally restricted to scene names."""

    def __init__(
        self,
        dataroot: str | os.PathLike,
        version: str = "v1.0-trainval",
        scenes: list[str] | None = None,
        lane_resolution: float = 1.0,
        lane_polygons: bool = True,
    ):
        self.dataroot = Path(dataroot)
        self.version = version
        self.lane_resolution = float(lane_resolution)
        self.lane_polygons = lane_polygons
        self._check_tables()
        from nuscenes import NuScenes  # deferred: the devkit import is slow

        try:
            self.nusc = NuScenes(version=version, dataroot=str(self.dataroot), verbose=False)
        except Exception as e:  # the devkit raises JSONDecodeError / AssertionError / KeyError / IndexError / Exception
            self._diagnose(e)
            raise DataError(
                f"{self.dataroot / version}: the nuScenes devkit cannot load it ({type(e).__name__}: {e})"
            ) from e
        self._check_loaded()
        by_name = {s["name"]: s for s in self.nusc.scene}
        if scenes is not None:
            missing = [n for n in scenes if n not in by_name]
            if missing:
                raise DataError(f"{self._file('scene')}: no scene named {missing[0]!r}")
        self._scenes = [by_name[n] for n in scenes] if scenes is not None else list(self.nusc.scene)
        self._samples: dict[str, list[dict]] = defaultdict(list)  # scene token -> samples by timestamp
        for s in self.nusc.sample:
            self._samples[s["scene_token"]].append(s)
        for v in self._samples.values():
            v.sort(key=lambda s: s["timestamp"])
        self._maps: dict[str, object] = {}
        self._lanes: dict[str, dict] = {}

    @staticmethod
    def input_files(dataroot: str | os.PathLike, version: str = "v1.0-trainval", **_ignored) -> tuple[Path, list[Path]]:
        """(dataroot, the files this source reads: the version's tables and the map expansion), for the cache."""
        root = Path(dataroot)
        return root, sorted((root / version).glob("*.json")) + sorted((root / "maps" / "expansion").glob("*.json"))

    def _file(self, table: str) -> Path:
        return self.dataroot / self.version / f"{table}.json"

    def _check_tables(self) -> None:
        if self.dataroot.exists() and not self.dataroot.is_dir():
            raise DataError(f"{self.dataroot}: nuScenes dataroot is a file, not a folder")
        if not self.dataroot.is_dir():
            raise DataError(f"{self.dataroot}: nuScenes dataroot does not exist")
        vdir = self.dataroot / self.version
        if vdir.exists() and not vdir.is_dir():
            raise DataError(f"{vdir}: version {self.version!r} is a file, not a folder of tables")
        if not vdir.is_dir():
            raise DataError(f"{vdir}: version folder {self.version!r} does not exist")
        for t in TABLES:
            if not self._file(t).is_file():
                raise DataError(f"{self._file(t)}: required nuScenes table is missing")

    def _diagnose(self, err: Exception) -> None:
        """After a devkit failure: re-read the tables and raise a DataError naming file, record and field."""
        tables: dict[str, list] = {}
        for t in TABLES:
            f = self._file(t)
            try:
                with open(f) as fh:
                    rows = json.load(fh)
            except json.JSONDecodeError as e:
                raise DataError(f"{f}: invalid JSON ({e})") from err
            if not isinstance(rows, list) or not all(isinstance(r, dict) for r in rows):
                raise DataError(f"{f}: expected a JSON list of records") from err
            for i, r in enumerate(rows):
                if "token" not in r:
                    raise DataError(f"{f}: record {i} has no 'token'") from err
                for key in REQUIRED_FIELDS.get(t, ()):
                    if key not in r:
                        raise DataError(f"{f}: record {r['token']!r} has no {key!r}") from err
            tables[t] = rows
        tokens = {t: {r["token"] for r in rows} for t, rows in tables.items()}
        for table, key, target in REFERENCES:
            for r in tables[table]:
                if key not in r:
                    raise DataError(f"{self._file(table)}: record {r['token']!r} has no {key!r}") from err
                if r[key] not in tokens[target]:
                    raise DataError(
                        f"{self._file(table)}: record {r['token']!r} has {key}={r[key]!r}, "
                        f"which is not a token of {target}.json"
                    ) from err
        if not tables["map"]:
            raise DataError(f"{self._file('map')}: the map table is empty") from err
        mapped = {lt for m in tables["map"] for lt in m["log_tokens"]}
        for r in tables["log"]:
            if r["token"] not in mapped:
                raise DataError(f"{self._file('log')}: log {r['token']!r} is not in any map.json log_tokens") from err

    def _check_loaded(self) -> None:
        """What the devkit does not check at load: unique tokens and scene names, scenes pointing to a log."""
        nusc = self.nusc
        for t in TABLES:
            records = getattr(nusc, t)
            if len(nusc._token2ind[t]) != len(records):
                raise DataError(f"{self._file(t)}: duplicate token {first_duplicate(records)!r}")
        names = Counter(s.get("name") for s in nusc.scene)
        twice = [n for n, c in names.items() if c > 1]
        if twice:
            raise DataError(
                f"{self._file('scene')}: scene name {twice[0]!r} is used by {names[twice[0]]} scenes "
                f"({len(twice)} names used twice); samples are keyed by scene name, so names must be unique"
            )
        for s in nusc.scene:
            if s.get("log_token") not in nusc._token2ind["log"]:
                raise DataError(
                    f"{self._file('scene')}: scene {s.get('name')!r} has log_token="
                    f"{s.get('log_token')!r}, which is not a token of log.json"
                )

    def __len__(self) -> int:
        return len(self._scenes)

    @property
    def num_scenes(self) -> int:
        return len(self._scenes)

    def scene_names(self) -> list[str]:
        return [s["name"] for s in self._scenes]

    def _map(self, name: str):
        if name not in self._maps:
            from nuscenes.map_expansion.map_api import NuScenesMap

            path = self.dataroot / "maps" / "expansion" / f"{name}.json"
            if not path.is_file():
                raise DataError(f"{path}: map expansion file is missing")
            try:
                nmap = NuScenesMap(dataroot=str(self.dataroot), map_name=name)
            except json.JSONDecodeError as e:
                raise DataError(f"{path}: invalid JSON ({e})") from e
            except Exception as e:  # the devkit raises bare Exception / KeyError / AssertionError
                raise DataError(f"{path}: the nuScenes map expansion cannot be loaded ({type(e).__name__}: {e})") from e
            self._maps[name] = nmap
            self._lanes[name] = self._lane_data(nmap, path)
        return self._maps[name]

    def _lane_data(self, nmap, path: Path) -> dict:
        """All lanes and lane connectors of a map: centrelines, connectivity, bounds (and polygons)."""
        from nuscenes.map_expansion.arcline_path_utils import discretize_lane

        ids = [r["token"] for r in nmap.lane] + [r["token"] for r in nmap.lane_connector]
        lines: dict[str, np.ndarray] = {}  # usable: >= 2 distinct points
        degenerate: dict[str, np.ndarray] = {}  # 1 point: kept, without links, to be counted downstream
        placed: dict[str, np.ndarray] = {}  # (2, 2) bounds of a lane without centreline points, from its polygon
        no_arcs = []
        for t in ids:
            arcs = nmap.arcline_path_3.get(t, [])
            if not arcs:
                no_arcs.append(t)
                pts = np.zeros((0, 2))
            else:
                try:
                    pts = _centerline(discretize_lane(arcs, self.lane_resolution))
                except (KeyError, TypeError, ValueError, ZeroDivisionError) as e:
                    raise DataError(f"{path}: arcline_path_3[{t!r}] is malformed ({type(e).__name__}: {e})") from e
            if len(pts) >= 2 and np.isfinite(pts).all():
                lines[t] = pts
            elif len(pts) and np.isfinite(pts).all():
                degenerate[t] = pts
            else:  # no (finite) point: placed by its polygon, if it has one, so that the scene counts it
                degenerate[t] = np.zeros((0, 2))
                where = self._polygon_bounds(nmap, t)
                if where is not None:
                    placed[t] = where
        if degenerate:
            log.warning(
                "%s: %d lanes have a centreline of fewer than 2 distinct points (e.g. %s; %d with an empty "
                "arcline_path_3 list); they are counted as lanes_unusable",
                path,
                len(degenerate),
                next(iter(degenerate)),
                len(no_arcs),
            )
        succ, pred = {}, {}
        for t in lines:
            c = nmap.connectivity.get(t, {})
            succ[t] = [o for o in c.get("outgoing", []) if o in lines]
            pred[t] = [i for i in c.get("incoming", []) if i in lines]
        for t in degenerate:
            succ[t], pred[t] = [], []
        everything = {**lines, **degenerate}
        far = np.full(4, np.inf) * np.array([1, 1, -1, -1])  # bounds that no window hits
        bounds = np.array(
            [
                np.r_[v.min(0), v.max(0)] if len(v) else np.r_[placed[t][0], placed[t][1]] if t in placed else far
                for t, v in everything.items()
            ]
        ).reshape(-1, 4)
        polys = None
        if self.lane_polygons:
            polys = {}
            for layer in (nmap.lane, nmap.lane_connector):
                for r in layer:
                    if r["token"] in lines and r.get("polygon_token"):
                        try:
                            poly = nmap.extract_polygon(r["polygon_token"])
                        except (KeyError, TypeError, ValueError) as e:  # a dangling node/polygon token
                            log.warning(
                                "%s: polygon of lane %s cannot be built (%s: %s); tested by its centreline only",
                                path,
                                r["token"],
                                type(e).__name__,
                                e,
                            )
                            continue
                        if poly.is_valid and not poly.is_empty:
                            polys[r["token"]] = poly
        drivable = [nmap.extract_polygon(p) for r in nmap.drivable_area for p in r["polygon_tokens"]]
        return {
            "ids": list(everything),
            "lines": everything,
            "succ": succ,
            "pred": pred,
            "bounds": bounds,
            "polys": polys,
            "drivable": unary_union(drivable) if drivable else None,
        }

    @staticmethod
    def _polygon_bounds(nmap, token: str) -> np.ndarray | None:
        """(2, 2) [min xy, max xy] of a lane's polygon, or None."""
        try:
            rec = nmap.get("lane", token) if token in nmap._token2ind["lane"] else nmap.get("lane_connector", token)
            b = nmap.extract_polygon(rec["polygon_token"]).bounds
        except Exception:  # no polygon token / a broken polygon: the lane stays unplaced
            return None
        return np.array([b[:2], b[2:]], dtype=np.float64) if len(b) == 4 else None

    def _get(self, table: str, token: str, where: str) -> dict:
        try:
            return self.nusc.get(table, token)
        except KeyError:
            raise DataError(f"{where}: {token!r} is not a token of {self._file(table).name}") from None

    def _tracks(self, rec: dict, samples: list[dict], slots: np.ndarray, T: int) -> tuple[dict[str, Track], Counter]:
        """Tracks by instance on the T-slot timeline (sample k at slot slots[k]); warns about prev/next pointers
        that disagree. Returns (tracks, counts of invalid headings)."""
        tracks: dict[str, Track] = {}
        bad: dict[str, np.ndarray] = {}  # instance -> (T,) invalid rotation quaternion
        anns = self.nusc._token2ind["sample_annotation"]
        broken = Counter()
        for s, k in zip(samples, slots):
            for at in s["anns"]:
                ann = self._get("sample_annotation", at, f"{self._file('sample')}: sample {s['token']!r}")
                inst = ann["instance_token"]
                if inst not in tracks:
                    tracks[inst] = Track(np.zeros((T, 2)), np.zeros(T, bool), np.full(T, np.nan), ann["category_name"])
                    bad[inst] = np.zeros(T, bool)
                try:
                    xy = np.asarray(ann["translation"][:2], dtype=np.float64)  # null -> NaN
                    rot = ann["rotation"]
                    if len(rot) != 4:
                        raise ValueError(f"rotation has {len(rot)} components, not 4")
                    yaw = _yaw(rot)
                except (KeyError, TypeError, ValueError) as e:
                    raise DataError(
                        f"{self._file('sample_annotation')}: record {at!r} has a malformed "
                        f"translation/rotation ({type(e).__name__}: {e})"
                    ) from e
                tr = tracks[inst]
                tr.xy[k] = xy if xy.shape == (2,) else np.nan
                tr.valid[k] = True
                tr.heading[k] = yaw
                bad[inst][k] = not math.isfinite(yaw)
                for key in ("prev", "next"):
                    if ann.get(key) and ann[key] not in anns:
                        broken[key] += 1
        if broken:
            log.warning(
                "scene %s: %d annotations have dangling prev/next pointers (%s); tracks are built "
                "from the sample order and ignore them",
                rec["name"],
                sum(broken.values()),
                dict(broken),
            )
        counts: Counter = Counter()
        for inst, b in bad.items():
            if b.any():
                filled, unknown = fill_headings(tracks[inst].xy, tracks[inst].valid, tracks[inst].heading, b)
                counts["headings_invalid"] += int(b.sum())
                counts["headings_from_displacement"] += filled
                counts["headings_unknown"] += unknown
        if counts:
            log.warning(
                "scene %s: %d of %d annotations have an invalid rotation (NaN/inf or all-zero quaternion) "
                "in %s; %d headings taken from the past displacement, %d left unknown",
                rec["name"],
                counts["headings_invalid"],
                sum(len(s["anns"]) for s in samples),
                self._file("sample_annotation"),
                counts["headings_from_displacement"],
                counts["headings_unknown"],
            )
        return tracks, counts

    def _scene(self, rec: dict) -> Scene:
        samples = self._samples.get(rec["token"], [])
        if not samples:
            raise DataError(f"{self._file('scene')}: scene {rec['name']!r} has no records in sample.json")
        ts = np.array([s["timestamp"] for s in samples], dtype=np.float64)
        if np.any(np.diff(ts) <= 0):
            raise DataError(
                f"{self._file('sample')}: scene {rec['name']!r} has two samples with the same "
                f"timestamp {int(ts[np.flatnonzero(np.diff(ts) <= 0)[0]])}"
            )
        step = float(np.median(np.diff(ts))) if len(ts) > 1 else US_PER_S * NUSC_DT
        if not 1e4 <= step <= 5e7:  # 10 ms .. 50 s between keyframes: not microseconds
            unit = "seconds" if step < 10 else "milliseconds" if step < 1e4 else "nanoseconds"
            raise DataError(
                f"{self._file('sample')}: scene {rec['name']!r} has timestamps {step:g} apart (median); nuScenes "
                f"timestamps are microseconds ({NUSC_DT} s = {US_PER_S * NUSC_DT:.0f}), these look like {unit}"
            )
        ts = (ts - ts[0]) / US_PER_S
        kept, slots, counts = timeline_slots(ts, NUSC_DT)
        if counts:
            log.warning(
                "scene %s: the timeline of %s does not follow the %.1f s keyframe rate (%s); windows never span a gap",
                rec["name"],
                self._file("sample"),
                NUSC_DT,
                dict(counts),
            )
        samples = [s for s, k in zip(samples, kept) if k]
        ts, slots = regular_timestamps(ts, kept, slots, NUSC_DT), slots[kept]
        tracks, heading_counts = self._tracks(rec, samples, slots, len(ts))
        counts.update(heading_counts)
        log_rec = self._get("log", rec["log_token"], f"{self._file('scene')}: scene {rec['name']!r}")
        map_name = log_rec.get("location")
        if not isinstance(map_name, str) or not map_name:
            raise DataError(f"{self._file('log')}: log {rec['log_token']!r} has no 'location' (map name)")
        self._map(map_name)
        data = self._lanes[map_name]
        pts = np.concatenate([t.xy[t.valid] for t in tracks.values()]) if tracks else np.zeros((0, 2))
        pts = pts[np.isfinite(pts).all(1)]  # a NaN/inf annotation must not empty the map window
        if len(pts):
            lo, hi = pts.min(0) - MAP_MARGIN, pts.max(0) + MAP_MARGIN
            b = data["bounds"]
            hit = (b[:, 0] <= hi[0]) & (b[:, 2] >= lo[0]) & (b[:, 1] <= hi[1]) & (b[:, 3] >= lo[1])
            ids = [t for t, h in zip(data["ids"], hit) if h]
            area = box(lo[0], lo[1], hi[0], hi[1])
            drivable = data["drivable"].intersection(area) if data["drivable"] is not None else None
        else:
            ids, drivable = [], None
        keep = set(ids)
        lanes = LaneGraph(
            centerlines={t: data["lines"][t] for t in ids},
            successors={t: [o for o in data["succ"][t] if o in keep] for t in ids},
            predecessors={t: [i for i in data["pred"][t] if i in keep] for t in ids},
            polygons={t: data["polys"][t] for t in ids if t in data["polys"]} if data["polys"] is not None else None,
        )
        return Scene(
            rec["name"],
            map_name,
            NUSC_DT,
            ts,
            tracks,
            lanes,
            drivable,
            counts={k: int(v) for k, v in counts.items() if v},
        )

    def scenes(self) -> Iterator[Scene]:
        """Scenes in table (or requested) order."""
        for rec in self._scenes:
            yield self._scene(rec)
