"""nuScenes source: reads scenes through the real devkit (`NuScenes` tables, `NuScenesMap` expansion) into
the internal `mtpp.data.scene.Scene` model. Any malformed input raises a one-line `DataError` naming the file.
"""
from __future__ import annotations

import json
import logging
import math
import os
from collections.abc import Iterator
from pathlib import Path

import numpy as np
from shapely.geometry import box
from shapely.ops import unary_union

from mtpp.data.scene import NUSC_DT, LaneGraph, Scene, Track
from mtpp.errors import DataError

log = logging.getLogger(__name__)

TABLES = ("category", "attribute", "visibility", "instance", "sensor", "calibrated_sensor", "ego_pose", "log",
          "scene", "sample", "sample_data", "sample_annotation", "map")
MAP_MARGIN = 100.0  # m around the scene's tracks for lanes and the drivable area


def _yaw(q: list[float]) -> float:
    """Yaw (rad, CCW from +x) of a [w, x, y, z] quaternion, as nuscenes.eval.common.utils.quaternion_yaw."""
    w, x, y, z = q
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def _centerline(poses: list[tuple[float, float, float]]) -> np.ndarray:
    """(N, 2) points without repeated junction points / zero-length segments."""
    pts = np.asarray(poses, dtype=np.float64).reshape(-1, 3)[:, :2]
    if len(pts) < 2:
        return pts
    keep = np.r_[True, np.linalg.norm(np.diff(pts, axis=0), axis=1) > 1e-6]
    return pts[keep]


class NuScenesSource:
    """Scenes of a nuScenes dataroot (real or the synthetic world), optionally restricted to scene names."""

    def __init__(self, dataroot: str | os.PathLike, version: str = "v1.0-trainval",
                 scenes: list[str] | None = None, lane_resolution: float = 1.0, lane_polygons: bool = False):
        self.dataroot = Path(dataroot)
        self.version = version
        self.lane_resolution = float(lane_resolution)
        self.lane_polygons = lane_polygons
        self._check_tables()
        from nuscenes import NuScenes  # noqa: deferred, the devkit import is slow

        try:
            self.nusc = NuScenes(version=version, dataroot=str(self.dataroot), verbose=False)
        except json.JSONDecodeError as e:
            self._find_bad_json()
            raise DataError(f"{self.dataroot / version}: invalid JSON in a table ({e})") from e
        except Exception as e:  # the devkit raises AssertionError / KeyError / IndexError / bare Exception
            raise DataError(f"{self.dataroot / version}: the nuScenes devkit cannot load it "
                            f"({type(e).__name__}: {e})") from e
        by_name = {s["name"]: s for s in self.nusc.scene}
        if scenes is not None:
            missing = [n for n in scenes if n not in by_name]
            if missing:
                raise DataError(f"{self.dataroot / version / 'scene.json'}: no scene named {missing[0]!r}")
        self._scenes = [by_name[n] for n in scenes] if scenes is not None else list(self.nusc.scene)
        self._maps: dict[str, object] = {}
        self._lanes: dict[str, dict] = {}

    def _check_tables(self) -> None:
        if not self.dataroot.is_dir():
            raise DataError(f"{self.dataroot}: nuScenes dataroot does not exist")
        vdir = self.dataroot / self.version
        if not vdir.is_dir():
            raise DataError(f"{vdir}: version folder {self.version!r} does not exist")
        for t in TABLES:
            f = vdir / f"{t}.json"
            if not f.is_file():
                raise DataError(f"{f}: required nuScenes table is missing")

    def _find_bad_json(self) -> None:
        for t in TABLES:
            f = self.dataroot / self.version / f"{t}.json"
            try:
                with open(f) as fh:
                    rows = json.load(fh)
            except json.JSONDecodeError as e:
                raise DataError(f"{f}: invalid JSON ({e})") from e
            if not isinstance(rows, list):
                raise DataError(f"{f}: expected a JSON list of records")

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
                raise DataError(f"{path}: the nuScenes map expansion cannot be loaded ({type(e).__name__}: {e})") \
                    from e
            self._maps[name] = nmap
            self._lanes[name] = self._lane_data(nmap, path)
        return self._maps[name]

    def _lane_data(self, nmap, path: Path) -> dict:
        """All lanes and lane connectors of a map: centrelines, connectivity, bounds (and polygons)."""
        from nuscenes.map_expansion.arcline_path_utils import discretize_lane

        ids = [r["token"] for r in nmap.lane] + [r["token"] for r in nmap.lane_connector]
        lines: dict[str, np.ndarray] = {}
        for t in ids:
            arcs = nmap.arcline_path_3.get(t, [])
            if not arcs:
                continue
            try:
                pts = _centerline(discretize_lane(arcs, self.lane_resolution))
            except (KeyError, TypeError, ValueError, ZeroDivisionError) as e:
                raise DataError(f"{path}: arcline_path_3[{t!r}] is malformed ({type(e).__name__}: {e})") from e
            if len(pts) >= 2:
                lines[t] = pts
        succ, pred = {}, {}
        for t in lines:
            c = nmap.connectivity.get(t, {})
            succ[t] = [o for o in c.get("outgoing", []) if o in lines]
            pred[t] = [i for i in c.get("incoming", []) if i in lines]
        bounds = np.array([np.r_[v.min(0), v.max(0)] for v in lines.values()]).reshape(-1, 4)
        polys = None
        if self.lane_polygons:
            polys = {}
            for layer in (nmap.lane, nmap.lane_connector):
                for r in layer:
                    if r["token"] in lines and r.get("polygon_token"):
                        polys[r["token"]] = nmap.extract_polygon(r["polygon_token"])
        drivable = [nmap.extract_polygon(p) for r in nmap.drivable_area for p in r["polygon_tokens"]]
        return {"ids": list(lines), "lines": lines, "succ": succ, "pred": pred, "bounds": bounds,
                "polys": polys, "drivable": unary_union(drivable) if drivable else None}

    def _scene(self, rec: dict) -> Scene:
        nusc = self.nusc
        samples = []
        tok = rec["first_sample_token"]
        while tok:
            s = nusc.get("sample", tok)
            samples.append(s)
            tok = s["next"]
        index = {s["token"]: k for k, s in enumerate(samples)}
        ts = np.array([s["timestamp"] for s in samples], dtype=np.float64)
        ts = (ts - ts[0]) / 1e6
        T = len(samples)
        tracks: dict[str, Track] = {}
        for s in samples:
            for at in s["anns"]:
                ann = nusc.get("sample_annotation", at)
                inst = ann["instance_token"]
                if inst not in tracks:
                    tracks[inst] = Track(np.zeros((T, 2)), np.zeros(T, bool), np.full(T, np.nan),
                                         ann["category_name"])
                k = index[s["token"]]
                tr = tracks[inst]
                tr.xy[k] = ann["translation"][:2]
                tr.valid[k] = True
                tr.heading[k] = _yaw(ann["rotation"])
        map_name = nusc.get("log", rec["log_token"])["location"]
        self._map(map_name)
        data = self._lanes[map_name]
        pts = np.concatenate([t.xy[t.valid] for t in tracks.values()]) if tracks else np.zeros((0, 2))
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
            polygons={t: data["polys"][t] for t in ids if t in data["polys"]} if data["polys"] is not None else None)
        return Scene(rec["name"], map_name, NUSC_DT, ts, tracks, lanes, drivable)

    def scenes(self) -> Iterator[Scene]:
        """Scenes in table (or requested) order."""
        for rec in self._scenes:
            yield self._scene(rec)
