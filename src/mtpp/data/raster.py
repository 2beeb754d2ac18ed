"""Drivable-area raster of a scene, rasterised once, and agent-frame patches sampled from it.

Conventions, stated once:
- World grid: `grid[iy, ix]` is the cell whose centre is (xmin + (ix + 0.5) r, ymin + (iy + 0.5) r),
  r the resolution in m; True where the centre lies in the drivable geometry.
- Sample frame -> world: world = R(rotation) @ frame + origin, R the CCW rotation matrix.
- Patch: (size, size), covering frame x and y in [-extent/2, extent/2]. Image convention with +y up:
  row 0 is the +y edge, column 0 the -x edge, so a road going +x in the frame runs left to right.
  `frame_to_pixel` gives the (row, col) of frame points, cell centres at integers.
- `rotate_patch(patch, a)` is what the patch of the frame rotated by `a` looks like, i.e. frame
  points p become R(a) p: rotate_patch(patch(o, phi), a) ~= patch(o, phi - a).
"""

from __future__ import annotations

import numpy as np
import shapely
from scipy import ndimage

_CHUNK = 32  # patches sampled per vectorised block (memory: chunk * size² * 2 float64)


def frame_cell_centres(size: int, extent_m: float) -> np.ndarray:
    """(size, size, 2) frame coordinates (x, y) in m of the patch cell centres."""
    step = extent_m / size  # m per pixel
    c = -extent_m / 2 + (np.arange(size) + 0.5) * step  # (size,) increasing
    x = np.broadcast_to(c[None, :], (size, size))  # columns go +x
    y = np.broadcast_to(c[::-1, None], (size, size))  # rows go -y (row 0 = +y)
    return np.stack([x, y], axis=-1)


def frame_to_pixel(points: np.ndarray, size: int = 64, extent_m: float = 128.0) -> np.ndarray:
    """(N, 2) frame points (x, y) m -> (N, 2) float (row, col); cell centres at integers."""
    points = np.asarray(points, dtype=np.float64)
    step = extent_m / size
    col = (points[..., 0] + extent_m / 2) / step - 0.5
    row = (extent_m / 2 - points[..., 1]) / step - 0.5
    return np.stack([row, col], axis=-1)


def rotate_patch(patch: np.ndarray, angle: float) -> np.ndarray:
    """Patch (size, size) or (C, size, size) as seen after rotating the frame coordinates by angle (rad).

    Nearest neighbour (order=0), same shape, zeros where the rotated patch has no data.
    """
    patch = np.asarray(patch)
    # Rows run along -y, so a CCW rotation in the (x, y) frame is a CCW rotation of the displayed
    # image; ndimage.rotate with axes=(-1, -2) (col, row) turns CCW as displayed for positive angles.
    return ndimage.rotate(patch, np.rad2deg(angle), axes=(-1, -2), reshape=False, order=0, mode="constant", cval=0)


class SceneRaster:
    """Boolean drivable grid over `bounds`, built once with shapely.contains_xy on cell centres."""

    def __init__(
        self,
        drivable: object | None,  # shapely (Multi)Polygon in world m; None = nothing drivable
        bounds: tuple[float, float, float, float] | None = None,  # (xmin, ymin, xmax, ymax) m
        # None = drivable.bounds
        resolution: float = 0.5,  # m per grid cell
    ) -> None:
        if resolution <= 0:
            raise ValueError(f"resolution must be > 0, got {resolution}")
        if bounds is None:
            if drivable is None or shapely.is_empty(drivable):
                raise ValueError("bounds are needed when the drivable geometry is None or empty")
            bounds = tuple(float(b) for b in shapely.bounds(drivable))
        xmin, ymin, xmax, ymax = (float(b) for b in bounds)
        if not (xmax > xmin and ymax > ymin):
            raise ValueError(f"empty bounds {bounds}")
        self.drivable = drivable
        self.resolution = float(resolution)
        self.origin = np.array([xmin, ymin])  # (2,) m, the grid's lower-left corner
        nx = int(np.ceil((xmax - xmin) / resolution))
        ny = int(np.ceil((ymax - ymin) / resolution))
        self.bounds = (xmin, ymin, xmin + nx * resolution, ymin + ny * resolution)
        if drivable is None or shapely.is_empty(drivable):
            self.grid = np.zeros((ny, nx), dtype=bool)
        else:
            shapely.prepare(drivable)
            cx = xmin + (np.arange(nx) + 0.5) * resolution  # (nx,) m
            cy = ymin + (np.arange(ny) + 0.5) * resolution  # (ny,) m
            X, Y = np.meshgrid(cx, cy)  # (ny, nx)
            self.grid = shapely.contains_xy(drivable, X, Y)  # (ny, nx) bool
        self._padded = np.pad(self.grid, 1).astype(np.uint8)  # (ny + 2, nx + 2), zero border

    @property
    def shape(self) -> tuple[int, int]:
        return self.grid.shape  # (ny, nx)

    def lookup(self, points_world: np.ndarray) -> np.ndarray:
        """Nearest grid cell value (bool) at world points (..., 2); False outside the grid or NaN."""
        p = np.asarray(points_world, dtype=np.float64)
        return self._lookup_xy(p[..., 0], p[..., 1]).astype(bool)

    def _lookup_xy(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        ny, nx = self.grid.shape
        # indices into the zero-bordered grid: clipping to the border maps everything outside to 0
        fx = np.nan_to_num((x - self.origin[0]) / self.resolution + 1.0, nan=-1.0)
        fy = np.nan_to_num((y - self.origin[1]) / self.resolution + 1.0, nan=-1.0)
        ix = np.clip(fx, 0.0, nx + 1.0).astype(np.intp)  # floor for values >= 0
        iy = np.clip(fy, 0.0, ny + 1.0).astype(np.intp)
        return self._padded[iy, ix]

    def patch(
        self,
        origin: np.ndarray,  # (2,) world m, the frame origin
        rotation: float,  # rad, frame x axis heading in the world
        size: int = 64,  # pixels per side
        extent_m: float = 128.0,  # m per side
    ) -> np.ndarray:
        """(size, size) uint8 drivable patch in the sample frame (see module conventions)."""
        return self.patches(np.asarray(origin, dtype=float)[None], np.array([rotation]), size, extent_m)[0]

    def patches(
        self,
        origins: np.ndarray,  # (N, 2) world m
        rotations: np.ndarray,  # (N,) rad
        size: int = 64,
        extent_m: float = 128.0,
    ) -> np.ndarray:
        """(N, size, size) uint8 patches, vectorised over N."""
        origins = np.asarray(origins, dtype=np.float64).reshape(-1, 2)
        rotations = np.asarray(rotations, dtype=np.float64).reshape(-1)
        if len(origins) != len(rotations):
            raise ValueError(f"{len(origins)} origins but {len(rotations)} rotations")
        frame = frame_cell_centres(size, extent_m).reshape(-1, 2)  # (S², 2) m
        out = np.zeros((len(origins), size, size), dtype=np.uint8)
        for a in range(0, len(origins), _CHUNK):
            o, th = origins[a : a + _CHUNK], rotations[a : a + _CHUNK]
            c, s = np.cos(th)[:, None], np.sin(th)[:, None]  # (n, 1)
            wx = c * frame[None, :, 0] - s * frame[None, :, 1] + o[:, :1]  # (n, S²) m
            wy = s * frame[None, :, 0] + c * frame[None, :, 1] + o[:, 1:]  # (n, S²) m
            out[a : a + _CHUNK] = self._lookup_xy(wx, wy).reshape(-1, size, size)
        return out

    def contains(self, points_world: np.ndarray) -> np.ndarray:
        """(N,) bool: exact shapely test of world points (N, 2) against the drivable geometry."""
        p = np.asarray(points_world, dtype=np.float64).reshape(-1, 2)
        if self.drivable is None or shapely.is_empty(self.drivable):
            return np.zeros(len(p), dtype=bool)
        finite = np.isfinite(p).all(axis=1)
        res = np.zeros(len(p), dtype=bool)
        res[finite] = shapely.contains_xy(self.drivable, p[finite, 0], p[finite, 1])
        return res
