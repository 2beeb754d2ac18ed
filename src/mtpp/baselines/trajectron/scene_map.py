"""A raster of our map for Trajectron++'s map encoder (int_ee_me): one `GeometricMap` per scene, from map data only.

Layers (`LAYERS`, the order of the CNN's 3 input channels), each 0 or 255 per pixel like process_data.py's masks:

0. `drivable`: the scene's drivable area (`Scene.drivable`, what MTPP's raster encoder sees). A source without
   one gets the union of its lane corridors: each lane's polygon, or its centreline buffered to `LANE_WIDTH_M`
   (the ScenarioNet source already builds its `drivable` this way). Official: lane | road_segment | drivable_area.
1. `lane_edges`: the outlines of the lane areas (each lane polygon's boundary, or of the buffered centreline),
   lanes and lane connectors alike, since the `LaneGraph` does not tell them apart. Official: road_divider.
2. `centrelines`: the lane centrelines (what MTPP's lane encoder sees). Official: lane_divider.

Lines are `LINE_WIDTH_PX` wide, as the devkit draws its line layers (cv2 thickness 2). The resolution is the
official 3 px/m (`PX_PER_M`). A pixel is set where its centre lies in the layer's geometry (shapely, through
`mtpp.data.raster.SceneRaster`).

Grid: `data[c, ix, iy]` (x first, as process_data.py) is the pixel whose centre is the scene-local point
((kx + ix + 0.5) / 3, (ky + iy + 0.5) / 3) m, and `homography` maps a scene-local point p to 3 p - (kx, ky), which
`GeometricMap.to_map_points` turns into that pixel index. The lattice is anchored at the local origin (kx, ky are
integers), so a larger extent only adds pixels: the extent covers the map geometry and every node position (the
package's crop needs the agent on or near the raster), and a crop around an agent is the same whatever the
extent, since every pixel outside the geometry is 0 either way. Hence the raster depends on the map only, never
on where agents go.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Final

import numpy as np
import shapely

from mtpp.data.raster import SceneRaster
from mtpp.domain import Scene
from mtpp.errors import DataError

PX_PER_M: Final[float] = 3.0  # pixels per metre (process_data.py: canvas 3 px/m, homography diag 3)
LINE_WIDTH_PX: Final[float] = 2.0  # width of a rasterised line (nuScenes devkit mask_for_lines: cv2 thickness 2)
LANE_WIDTH_M: Final[float] = 3.5  # m, corridor of a lane without polygon (the ScenarioNet source's fallback)
MAX_SIDE_PX: Final[int] = 6000  # px (2 km at 3 px/m) per side: a larger scene map is refused
LAYERS: Final[tuple[str, ...]] = ("drivable", "lane_edges", "centrelines")


@dataclass
class MapRaster:
    data: np.ndarray  # (3, nx, ny) uint8 in {0, 255}, LAYERS order, x first
    corner: np.ndarray  # (2,) int64 (kx, ky): pixel (0, 0) covers local [kx, kx + 1) / 3 x [ky, ky + 1) / 3 m

    @property
    def homography(self) -> np.ndarray:
        """(3, 3) scene-local metres -> pixel indices, as `GeometricMap.to_map_points` applies it."""
        k = PX_PER_M
        return np.array([[k, 0.0, -self.corner[0]], [0.0, k, -self.corner[1]], [0.0, 0.0, 1.0]])


def _finite_lines(scene: Scene) -> dict[str, np.ndarray]:
    return {
        lid: np.asarray(line, np.float64)
        for lid, line in scene.lanes.centerlines.items()
        if len(line) >= 2 and np.isfinite(line).all()
    }


def lane_areas(scene: Scene) -> list:
    """Each lane's area in world metres: its polygon, or its centreline buffered to LANE_WIDTH_M."""
    polys = scene.lanes.polygons or {}
    lines = _finite_lines(scene)
    out = [polys[lid] for lid in scene.lanes.centerlines if lid in polys]
    out += [shapely.buffer(shapely.LineString(xy), LANE_WIDTH_M / 2) for lid, xy in lines.items() if lid not in polys]
    return [a for a in out if a is not None and not shapely.is_empty(a)]


def layer_geometry(scene: Scene) -> list:
    """The three LAYERS as shapely geometries in world metres (None where a layer is empty)."""
    areas = lane_areas(scene)
    half = LINE_WIDTH_PX / PX_PER_M / 2
    drivable = scene.drivable if scene.drivable is not None else (shapely.union_all(areas) if areas else None)
    edges = shapely.union_all([shapely.buffer(shapely.boundary(a), half) for a in areas]) if areas else None
    lines = list(_finite_lines(scene).values())
    centre = shapely.buffer(shapely.MultiLineString(lines), half) if lines else None
    return [g if g is not None and not shapely.is_empty(g) else None for g in (drivable, edges, centre)]


def rasterize(scene: Scene, offset: np.ndarray, points: np.ndarray | None = None) -> MapRaster:
    """The scene's map raster in its Trajectron++ frame (local = world - offset (2,)); `points` (N, 2) local metres
    that the raster must also cover (the nodes' positions: only the extent, see the module docstring)."""
    offset = np.asarray(offset, np.float64)
    geoms = layer_geometry(scene)
    boxes = [np.asarray(shapely.bounds(g)).reshape(2, 2) - offset for g in geoms if g is not None]  # (2, 2) each
    if points is not None and len(points):
        p = np.asarray(points, np.float64).reshape(-1, 2)
        p = p[np.isfinite(p).all(1)]
        if len(p):
            boxes.append(np.stack([p.min(0), p.max(0)]))
    if not boxes:
        boxes = [np.zeros((2, 2))]
    lo, hi = np.min([b[0] for b in boxes], axis=0), np.max([b[1] for b in boxes], axis=0)
    corner = np.floor(lo * PX_PER_M).astype(np.int64) - 1  # (2,) one pixel of margin
    size = np.ceil(hi * PX_PER_M).astype(np.int64) + 1 - corner  # (2,) pixels (nx, ny)
    if size.max() > MAX_SIDE_PX:
        raise DataError(
            f"scene {scene.name}: its map raster for Trajectron++ would be {size[0]} x {size[1]} px at {PX_PER_M:g} "
            f"px/m (more than {MAX_SIDE_PX} a side): the scene's map or agents span over "
            f"{MAX_SIDE_PX / PX_PER_M:.0f} m"
        )
    res = 1.0 / PX_PER_M
    x0, y0 = corner * res + offset  # world metres of the raster's lower-left corner
    bounds = (x0, y0, x0 + size[0] * res, y0 + size[1] * res)
    data = np.zeros((len(LAYERS), int(size[0]), int(size[1])), np.uint8)
    for c, g in enumerate(geoms):
        if g is not None:
            grid = SceneRaster(g, bounds, res).grid  # (ny', nx') bool, rows along y
            data[c] = 255 * grid.T[: size[0], : size[1]]
    return MapRaster(data, corner)


def map_summary(hp: dict) -> dict | None:
    """What a run's trajectron.json records of the map: None for int_ee, the raster's layers and sizes for int_ee_me."""
    if not hp["use_map_encoding"]:
        return None
    return {"layers": list(LAYERS), "px_per_m": PX_PER_M, "patch_px": list(hp["map_encoder"]["VEHICLE"]["patch_size"])}


def geometric_map(tt, raster: MapRaster):
    """The package's `GeometricMap` of a raster (its `description` names the layers)."""
    return tt.GeometricMap(data=raster.data, homography=raster.homography, description=", ".join(LAYERS))


__all__ = [
    "PX_PER_M",
    "LINE_WIDTH_PX",
    "LANE_WIDTH_M",
    "LAYERS",
    "MapRaster",
    "layer_geometry",
    "rasterize",
    "map_summary",
    "geometric_map",
]
