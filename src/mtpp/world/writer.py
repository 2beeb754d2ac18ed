"""Writes a synthetic world in the nuScenes on-disk format: the 13 tables under DATAROOT/<version>/, the
map expansion JSON of all four map names, the map mask PNGs and maps/prediction/prediction_scenes.json.

See docs/nuscenes-format.md for what the devkit (1.2.0) reads; tokens are md5 hex strings (no '_').
"""

from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path

import numpy as np
from PIL import Image
from shapely.geometry import Polygon

from mtpp.sources.nusc import TABLES  # the 13 tables the devkit loads
from mtpp.world.geometry import arcline_records
from mtpp.world.roads import Town
from mtpp.world.shapes import TownShapes
from mtpp.world.traffic import SceneSim

MAP_NAMES = ("singapore-onenorth", "singapore-hollandvillage", "singapore-queenstown", "boston-seaport")
CANVAS = {
    "singapore-onenorth": (1585.6, 2025.0),
    "singapore-hollandvillage": (2808.3, 2922.9),
    "singapore-queenstown": (3228.6, 3687.1),
    "boston-seaport": (2979.5, 2118.1),
}  # m, devkit hard-coded
LAYERS = (
    "polygon",
    "line",
    "node",
    "drivable_area",
    "road_segment",
    "road_block",
    "lane",
    "ped_crossing",
    "walkway",
    "stop_line",
    "carpark_area",
    "road_divider",
    "lane_divider",
    "traffic_light",
    "lane_connector",
)
CATEGORIES = ("vehicle.car", "vehicle.truck", "vehicle.bus.rigid", "human.pedestrian.adult")
ATTRIBUTES = ("vehicle.moving", "vehicle.stopped", "vehicle.parked", "pedestrian.moving", "pedestrian.standing")
SCENE_START_US = 1531883530447423  # µs, first scene start (non-round, like the real logs)
KEYFRAME_US = 500_000  # µs between samples (2 Hz)
MIN_FUTURE = 12  # annotations after the current one for a prediction_scenes entry (6 s)


def token(*parts: object) -> str:
    """Deterministic 32-hex token."""
    return hashlib.md5(":".join(map(str, parts)).encode()).hexdigest()


def map_token(*parts: object) -> str:
    """Deterministic uuid-style token, as the real map expansion uses."""
    h = token(*parts)
    return f"{h[:8]}-{h[8:12]}-{h[12:16]}-{h[16:20]}-{h[20:]}"


def _dump(path: Path, obj: object) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w") as f:  # dumps, not dump: only the one-shot encoder is the fast C one
        f.write(json.dumps(obj, separators=(",", ":")))


class _MapBuilder:
    """Collects map expansion records; nodes are shared by coordinate (1 mm)."""

    def __init__(self, map_name: str, salt: str):
        self.map_name, self.salt = map_name, salt
        self.layers: dict[str, list] = {k: [] for k in LAYERS}
        self._nodes: dict[tuple[int, int], str] = {}

    def tok(self, *parts: object) -> str:
        return map_token(self.salt, self.map_name, *parts)

    def node(self, x: float, y: float) -> str:
        key = (round(x * 1000), round(y * 1000))
        if key not in self._nodes:
            t = self.tok("node", len(self._nodes))
            self._nodes[key] = t
            self.layers["node"].append({"token": t, "x": float(x), "y": float(y)})
        return self._nodes[key]

    def polygon(self, poly: Polygon) -> str:
        t = self.tok("polygon", len(self.layers["polygon"]))
        ext = [self.node(x, y) for x, y in list(poly.exterior.coords)[:-1]]
        holes = [{"node_tokens": [self.node(x, y) for x, y in list(r.coords)[:-1]]} for r in poly.interiors]
        self.layers["polygon"].append({"token": t, "exterior_node_tokens": ext, "holes": holes})
        return t

    def line(self, coords: list[tuple[float, float]]) -> str:
        t = self.tok("line", len(self.layers["line"]))
        self.layers["line"].append({"token": t, "node_tokens": [self.node(x, y) for x, y in coords]})
        return t


def _polys(geom: object) -> list[Polygon]:
    return [g for g in getattr(geom, "geoms", [geom]) if isinstance(g, Polygon) and not g.is_empty]


def map_json(map_name: str, town: Town | None, shapes: TownShapes | None, salt: str) -> dict:
    """The expansion JSON of one map (all layers empty when town is None)."""
    mb = _MapBuilder(map_name, salt)
    arcs: dict[str, list] = {}
    conn: dict[str, dict] = {}
    if town is not None and shapes is not None:
        da = mb.tok("drivable_area")
        mb.layers["drivable_area"].append(
            {"token": da, "polygon_tokens": [mb.polygon(p) for p in _polys(shapes.drivable)]}
        )
        for i, p in enumerate(shapes.junction_polys):
            mb.layers["road_segment"].append(
                {
                    "token": mb.tok("junction", i),
                    "polygon_token": mb.polygon(p),
                    "is_intersection": True,
                    "drivable_area_token": da,
                }
            )
        for i, p in enumerate(shapes.road_polys):
            for q in _polys(p):
                mb.layers["road_segment"].append(
                    {
                        "token": mb.tok("road", i, len(mb.layers["road_segment"])),
                        "polygon_token": mb.polygon(q),
                        "is_intersection": False,
                        "drivable_area_token": da,
                    }
                )
        for i, p in enumerate(shapes.walkways):
            mb.layers["walkway"].append({"token": mb.tok("walkway", i), "polygon_token": mb.polygon(p)})
        chunk_tok = {key: mb.tok("lane", *key) for key in shapes.chunk_prims}
        conn_tok = {pi: mb.tok("connector", pi) for pi in town.connectors() if town.paths[pi].in_map}
        src_of = {c: pi for pi in town.lanes() for c in town.paths[pi].outgoing.values()}
        into: dict[int, list[str]] = {}  # lane path -> map connectors ending at its start
        for q, t in conn_tok.items():
            into.setdefault(town.paths[q].dst, []).append(t)
        for (pi, c), prims in shapes.chunk_prims.items():
            p = town.paths[pi]
            t = chunk_tok[(pi, c)]
            poly = shapes.chunk_polys[(pi, c)]
            ring = list(poly.exterior.coords)[:-1]
            half = len(ring) // 2
            from_line = mb.line([ring[-1], ring[0]])  # right and left edge at the chunk start
            to_line = mb.line([ring[half - 1], ring[half]])
            mb.layers["lane"].append(
                {
                    "token": t,
                    "polygon_token": mb.polygon(poly),
                    "lane_type": "CAR",
                    "from_edge_line_token": from_line,
                    "to_edge_line_token": to_line,
                    "left_lane_divider_segments": [],
                    "right_lane_divider_segments": [],
                }
            )
            arcs[t] = arcline_records(prims)
            last = c == len(p.chunks) - 1
            incoming = [chunk_tok[(pi, c - 1)]] if c > 0 else into.get(pi, [])
            outgoing = (
                [chunk_tok[(pi, c + 1)]] if not last else [conn_tok[q] for q in p.outgoing.values() if q in conn_tok]
            )
            conn[t] = {"incoming": incoming, "outgoing": outgoing}
            if last and p.end is not None:
                x, y, yaw = prims[-1].end()
                u, n = np.array([math.cos(yaw), math.sin(yaw)]), np.array([-math.sin(yaw), math.cos(yaw)])
                c0 = np.array([x, y]) - 0.6 * u
                pts = [
                    c0 + sx * town.lane_width / 2 * n + sy * 0.3 * u for sx, sy in ((-1, -1), (1, -1), (1, 1), (-1, 1))
                ]
                mb.layers["stop_line"].append(
                    {
                        "token": mb.tok("stop", pi),
                        "polygon_token": mb.polygon(Polygon(pts)),
                        "stop_line_type": "TRAFFIC_LIGHT",
                        "ped_crossing_tokens": [],
                        "traffic_light_tokens": [],
                        "road_block_token": "",
                    }
                )
        for pi, t in conn_tok.items():
            p = town.paths[pi]
            mb.layers["lane_connector"].append({"token": t, "polygon_token": mb.polygon(shapes.connector_polys[pi])})
            arcs[t] = arcline_records(p.prims(town))
            conn[t] = {
                "incoming": [chunk_tok[(src_of[pi], len(town.paths[src_of[pi]].chunks) - 1)]],
                "outgoing": [chunk_tok[(p.dst, 0)]],
            }
    out = {"version": "1.3", "canvas_edge": list(CANVAS[map_name])}
    out.update(mb.layers)
    out["arcline_path_3"] = arcs
    out["connectivity"] = conn
    return out


def write_maps(dataroot: Path, towns: dict[str, tuple[Town, TownShapes]], salt: str) -> None:
    """maps/expansion/<name>.json for all four names, plus each map mask PNG (a small placeholder)."""
    for name in MAP_NAMES:
        town, shapes = towns.get(name, (None, None))
        _dump(dataroot / "maps" / "expansion" / f"{name}.json", map_json(name, town, shapes, salt))
        Image.new("L", (200, 200), 0).save(dataroot / "maps" / f"{token('mask', name)}.png")


def write_tables(dataroot: Path, version: str, scenes: list[tuple[str, str, SceneSim]], salt: str) -> dict:
    """The 13 tables and prediction_scenes.json. scenes: (scene name, map name, simulation) in order."""
    T: dict[str, list] = {k: [] for k in TABLES}
    cat_tok = {c: token(salt, "category", c) for c in CATEGORIES}
    T["category"] = [
        {"token": cat_tok[c], "name": c, "description": f"synthetic {c}", "index": i} for i, c in enumerate(CATEGORIES)
    ]
    att_tok = {a: token(salt, "attribute", a) for a in ATTRIBUTES}
    T["attribute"] = [{"token": att_tok[a], "name": a, "description": a} for a in ATTRIBUTES]
    T["visibility"] = [
        {"token": str(i + 1), "level": lvl, "description": f"visibility {lvl}"}
        for i, lvl in enumerate(("v0-40", "v40-60", "v60-80", "v80-100"))
    ]
    sensor, calib = token(salt, "sensor"), token(salt, "calibrated_sensor")
    T["sensor"] = [{"token": sensor, "channel": "LIDAR_TOP", "modality": "lidar"}]
    T["calibrated_sensor"] = [
        {
            "token": calib,
            "sensor_token": sensor,
            "translation": [0.943, 0.0, 1.84],
            "rotation": [0.7071, 0.0, 0.0, 0.7071],
            "camera_intrinsic": [],
        }
    ]
    logs = {m: token(salt, "log", m) for m in dict.fromkeys(m for _n, m, _s in scenes)}
    T["log"] = [
        {"token": t, "logfile": f"synthetic-{m}", "vehicle": "n008", "date_captured": "2018-07-18", "location": m}
        for m, t in logs.items()
    ]
    T["map"] = [
        {
            "token": token(salt, "map", m),
            "log_tokens": [logs[m]] if m in logs else [],
            "category": "semantic_prior",
            "filename": f"maps/{token('mask', m)}.png",
        }
        for m in MAP_NAMES
    ]
    pred: dict[str, list[str]] = {}
    agent_samples = 0
    for si, (name, map_name, sim) in enumerate(scenes):
        K = len(sim.ego)
        st = token(salt, "scene", name)
        samples = [token(salt, "sample", name, k) for k in range(K)]
        t0 = SCENE_START_US + si * 1_000_000_000 + si * 7919
        for k in range(K):
            ts = t0 + k * KEYFRAME_US
            T["sample"].append(
                {
                    "token": samples[k],
                    "timestamp": ts,
                    "scene_token": st,
                    "prev": samples[k - 1] if k else "",
                    "next": samples[k + 1] if k < K - 1 else "",
                }
            )
            ep, sd = token(salt, "ego", name, k), token(salt, "sd", name, k)
            x, y, yaw = sim.ego[k]
            T["ego_pose"].append(
                {
                    "token": ep,
                    "timestamp": ts,
                    "translation": [float(x), float(y), 0.0],
                    "rotation": [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)],
                }
            )
            T["sample_data"].append(
                {
                    "token": sd,
                    "sample_token": samples[k],
                    "ego_pose_token": ep,
                    "calibrated_sensor_token": calib,
                    "timestamp": ts,
                    "fileformat": "pcd",
                    "is_key_frame": True,
                    "height": 0,
                    "width": 0,
                    "filename": f"samples/LIDAR_TOP/{name}__LIDAR_TOP__{ts}.pcd.bin",
                    "prev": token(salt, "sd", name, k - 1) if k else "",
                    "next": token(salt, "sd", name, k + 1) if k < K - 1 else "",
                }
            )
        T["scene"].append(
            {
                "token": st,
                "name": name,
                "description": f"synthetic traffic, {map_name}",
                "log_token": logs[map_name],
                "nbr_samples": K,
                "first_sample_token": samples[0],
                "last_sample_token": samples[-1],
            }
        )
        entries = []
        for ai, ag in enumerate(sim.agents):
            it = token(salt, "instance", name, ai)
            n = len(ag.xy)
            anns = [token(salt, "ann", name, ai, j) for j in range(n)]
            T["instance"].append(
                {
                    "token": it,
                    "category_token": cat_tok[ag.category],
                    "nbr_annotations": n,
                    "first_annotation_token": anns[0],
                    "last_annotation_token": anns[-1],
                }
            )
            vehicle = ag.category.startswith("vehicle.")
            for j in range(n):
                if ag.parked:
                    att = "vehicle.parked"
                elif vehicle:
                    att = "vehicle.moving" if ag.speed[j] > 0.3 else "vehicle.stopped"
                else:
                    att = "pedestrian.moving" if ag.speed[j] > 0.2 else "pedestrian.standing"
                yaw = float(ag.yaw[j])
                T["sample_annotation"].append(
                    {
                        "token": anns[j],
                        "sample_token": samples[ag.first + j],
                        "instance_token": it,
                        "visibility_token": "4",
                        "attribute_tokens": [att_tok[att]],
                        "translation": [float(ag.xy[j, 0]), float(ag.xy[j, 1]), ag.size[2] / 2],
                        "size": list(ag.size),
                        "rotation": [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)],
                        "prev": anns[j - 1] if j else "",
                        "next": anns[j + 1] if j < n - 1 else "",
                        "num_lidar_pts": 20,
                        "num_radar_pts": 0,
                    }
                )
                if vehicle and not ag.parked and n - 1 - j >= MIN_FUTURE:
                    entries.append(f"{it}_{samples[ag.first + j]}")
            if vehicle and not ag.parked:
                agent_samples += max(0, n - 16)
        pred[name] = entries
    for k, rows in T.items():
        _dump(dataroot / version / f"{k}.json", rows)
    _dump(dataroot / "maps" / "prediction" / "prediction_scenes.json", pred)
    return {
        "agent_samples": agent_samples,
        "prediction_tokens": sum(len(v) for v in pred.values()),
        "annotations": len(T["sample_annotation"]),
    }
