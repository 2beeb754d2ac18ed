"""SceneRaster on a hand-built straight road: cells, orientation, rotation consistency, contains."""

from __future__ import annotations

import numpy as np
import pytest
import shapely

from mtpp.data.raster import SceneRaster, frame_cell_centres, frame_to_pixel, rotate_patch

# A road along +x: x in [-100, 100], y in [-4, 4] (8 m wide), plus a side street going +y at x = 20.
ROAD = shapely.box(-100.0, -4.0, 100.0, 4.0)
SIDE = shapely.box(16.0, 4.0, 24.0, 60.0)
MAP = shapely.union_all([ROAD, SIDE])
BOUNDS = (-120.0, -80.0, 120.0, 80.0)
SIZE, EXTENT = 64, 128.0  # 2 m pixels


@pytest.fixture(scope="module")
def raster() -> SceneRaster:
    return SceneRaster(MAP, BOUNDS, resolution=0.5)


def _value_at(patch: np.ndarray, xy_frame) -> int:
    r, c = np.floor(frame_to_pixel(np.array([xy_frame]), SIZE, EXTENT)[0] + 0.5).astype(int)
    return int(patch[r, c])


def test_grid_built_once(raster):
    assert raster.grid.shape == (320, 480) and raster.grid.dtype == bool
    assert raster.grid.sum() * 0.25 == pytest.approx(MAP.area, rel=0.01)


def test_patch_cells_inside_outside(raster):
    p = raster.patch(np.array([0.0, 0.0]), 0.0, SIZE, EXTENT)
    assert p.shape == (SIZE, SIZE) and p.dtype == np.uint8
    assert _value_at(p, (0.0, 0.0)) == 1 and _value_at(p, (-50.0, 1.0)) == 1
    assert _value_at(p, (0.0, 20.0)) == 0 and _value_at(p, (-30.0, -20.0)) == 0
    assert _value_at(p, (21.0, 40.0)) == 1  # side street
    # the road is 8 m = 4 pixel rows, across the full width
    assert p.sum(axis=1).max() == SIZE and (p.sum(axis=1) == SIZE).sum() == 4
    # every pixel agrees with the exact geometry at its centre
    world = frame_cell_centres(SIZE, EXTENT).reshape(-1, 2)
    exact = shapely.contains_xy(MAP, world[:, 0], world[:, 1]).reshape(SIZE, SIZE)
    np.testing.assert_array_equal(p.astype(bool), exact)


def test_orientation_row0_is_plus_y(raster):
    p = raster.patch(np.array([0.0, 0.0]), 0.0, SIZE, EXTENT)
    # the side street (x 16..24 m, y 4..60 m) is right of centre (cols 40..43) and above the road:
    # rows 2..29 (y 59..5 m), none below the road (rows 34.., y < -4 m)
    assert p[2:30, 40:44].all() and not p[34:, 40:44].any() and not p[2:30, :40].any()
    # frame rotated by +90 deg: frame +x is world +y, so the road (world x) runs vertically
    q = raster.patch(np.array([0.0, 0.0]), np.pi / 2, SIZE, EXTENT)
    assert (q.sum(axis=0) == SIZE).sum() == 4  # four full columns
    # side street (world +y at x=20) is now frame +x at frame y = -20: right half, below centre
    assert _value_at(q, (40.0, -20.0)) == 1 and _value_at(q, (40.0, 20.0)) == 0


def test_outside_grid_is_zero(raster):
    p = raster.patch(np.array([500.0, 500.0]), 0.3, SIZE, EXTENT)
    assert p.sum() == 0
    edge = raster.patch(np.array([100.0, 0.0]), 0.0, SIZE, EXTENT)  # road stops at x = 100
    assert _value_at(edge, (-10.0, 0.0)) == 1 and _value_at(edge, (10.0, 0.0)) == 0


def test_batched_equals_single(raster):
    rng = np.random.default_rng(0)
    origins = rng.uniform(-60, 60, size=(300, 2))
    rots = rng.uniform(-np.pi, np.pi, size=300)
    batch = raster.patches(origins, rots, SIZE, EXTENT)
    assert batch.shape == (300, SIZE, SIZE)
    for i in (0, 17, 299):
        np.testing.assert_array_equal(batch[i], raster.patch(origins[i], rots[i], SIZE, EXTENT))


@pytest.mark.parametrize("theta", [np.pi / 2, -np.pi / 2, 0.4, -1.1])
def test_rotate_patch_matches_rotated_frame(raster, theta):
    origin, phi = np.array([10.0, 1.0]), 0.25
    p = raster.patch(origin, phi, SIZE, EXTENT)
    rotated = rotate_patch(p, theta)
    # a point on the road, in the patch frame, rotated by theta, is on the road in the rotated patch
    for pt_world in ([30.0, 0.0], [-20.0, 2.0], [20.0, 40.0]):
        world_to_frame = np.array([[np.cos(phi), np.sin(phi)], [-np.sin(phi), np.cos(phi)]])
        pf = world_to_frame @ (np.asarray(pt_world) - origin)
        assert _value_at(p, pf) == 1
        c, s = np.cos(theta), np.sin(theta)
        assert _value_at(rotated, np.array([[c, -s], [s, c]]) @ pf) == 1
    # and the whole rotated patch is the patch of the frame turned by -theta (inside the visible disc)
    expected = raster.patch(origin, phi - theta, SIZE, EXTENT)
    rr, cc = np.mgrid[:SIZE, :SIZE] - (SIZE - 1) / 2
    disc = rr**2 + cc**2 < (SIZE / 2 - 1) ** 2
    mismatch = np.mean(rotated[disc] != expected[disc])
    assert mismatch < (0.001 if abs(abs(theta) - np.pi / 2) < 1e-12 else 0.03), mismatch


def test_contains_exact(raster):
    pts = np.array([[0.0, 3.99], [0.0, 4.01], [20.0, 59.0], [200.0, 0.0], [np.nan, 0.0]])
    np.testing.assert_array_equal(raster.contains(pts), [True, False, True, False, False])


def test_no_drivable():
    r = SceneRaster(None, (0.0, 0.0, 10.0, 10.0))
    assert r.patch(np.array([5.0, 5.0]), 0.0).sum() == 0
    assert not r.contains(np.array([[5.0, 5.0]])).any()
    with pytest.raises(ValueError):
        SceneRaster(None)
