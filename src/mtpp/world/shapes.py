"""Polygons of a synthetic town: lane and connector areas, road and junction surfaces, the drivable area
(roads, parking strips and junctions) and the sidewalks, all as shapely geometry in map metres.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from shapely.geometry import LineString, MultiPoint, Polygon
from shapely.ops import unary_union

from mtpp.world.geometry import Prim, clip, offset, sample
from mtpp.world.roads import WALKWAY_WIDTH, Town

POLY_STEP = 1.0  # m, sampling of curves for polygons


@dataclass
class TownShapes:
    chunk_prims: dict[tuple[int, int], list[Prim]]  # (lane path, chunk index) -> centreline
    chunk_polys: dict[tuple[int, int], Polygon]
    connector_polys: dict[int, Polygon]  # connector path -> polygon
    road_polys: list[Polygon]  # per road (incl. parking strips)
    junction_polys: list[Polygon]
    drivable: Polygon  # union (possibly a MultiPolygon)
    walkways: list[Polygon]


def strip(prims: list[Prim], width: float) -> Polygon:
    """Polygon of constant width around a centreline (edges offset +-width/2 along the normals)."""
    _s, poses, _k = sample(prims, POLY_STEP)
    n = np.stack([-np.sin(poses[:, 2]), np.cos(poses[:, 2])], axis=1)
    left = poses[:, :2] + width / 2 * n
    right = poses[:, :2] - width / 2 * n
    return Polygon(np.concatenate([left, right[::-1]]))


def town_shapes(town: Town) -> TownShapes:
    w = town.lane_width
    chunk_prims, chunk_polys, connector_polys = {}, {}, {}
    for pi in town.lanes():
        p = town.paths[pi]
        geom = town.geoms[p.geom].prims
        for c, (a, b) in enumerate(p.chunks):
            prims = offset(clip(geom, a, b), p.d)
            chunk_prims[(pi, c)] = prims
            chunk_polys[(pi, c)] = strip(prims, w)
    for pi in town.connectors():
        connector_polys[pi] = strip(town.paths[pi].prims(town), w)

    road_polys = []
    for road in town.roads:
        _s, poses, _k = sample(road.prims, POLY_STEP)
        road_polys.append(LineString(poses[:, :2]).buffer(road.half_width, cap_style="flat", join_style="round"))
    junction_polys = []
    for jn in town.junctions:
        pts = []
        for arm, ang in jn.arms.items():
            hw = town.roads[jn.roads[arm]].half_width
            u = np.array([math.cos(ang), math.sin(ang)])
            n = np.array([-u[1], u[0]])
            for side in (-1, 1):
                pts.append(jn.center + (jn.setback + 0.3) * u + side * hw * n)
                pts.append(jn.center + (hw + 1.0) * u + side * hw * n)  # square corners, not a diamond
        junction_polys.append(MultiPoint(pts).convex_hull)
    drivable = unary_union(road_polys + junction_polys).simplify(0.01)

    walk = []
    for road in town.roads:
        _s, poses, _k = sample(road.prims, POLY_STEP)
        line = LineString(poses[:, :2])
        outer = line.buffer(road.half_width + WALKWAY_WIDTH, cap_style="flat")
        walk.append(outer.difference(line.buffer(road.half_width, cap_style="flat")))
    walk_union = unary_union(walk).difference(drivable.buffer(0.01))
    walkways = [g for g in getattr(walk_union, "geoms", [walk_union]) if g.area > 5.0]
    return TownShapes(chunk_prims, chunk_polys, connector_polys, road_polys, junction_polys, drivable, walkways)
