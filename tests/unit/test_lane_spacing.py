"""Lane input points are exactly `spacing` apart along the stitched lane, also across chunk joins.

Each chunk is resampled on its own at 0, 5, 10, ... m (its last partial step dropped), so the chain of
stitched chunks is resampled again along its polyline, from the nearest point l_a on.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest
import shapely

from mtpp.data.lane_geometry import JOIN_TOL_M, arc_length, resample_polyline
from mtpp.data.lane_index import LaneIndex
from mtpp.data.lanes_reference import select_lanes_with_reason

_BENCH = Path(__file__).resolve().parents[2] / "benchmarks" / "bench_lanes.py"
_spec = importlib.util.spec_from_file_location("bench_lanes", _BENCH)
bench = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(bench)

E = np.array([1.0, 0.0])


def chain(lengths: list[float], headings_deg: list[float], start=(0.0, 0.0), step: float = 1.0):
    """Straight chunks joined end to start: chunk k is lengths[k] m long at headings_deg[k].
    Returns (centerlines id -> (N, 2), successors), ids "c0", "c1", ..."""
    raw, succ, p = {}, {}, np.asarray(start, float)
    for k, (length, deg) in enumerate(zip(lengths, headings_deg)):
        u = np.array([np.cos(np.radians(deg)), np.sin(np.radians(deg))])
        n = max(1, int(round(length / step)))
        raw[f"c{k}"] = p + np.linspace(0.0, length, n + 1)[:, None] * u
        succ[f"c{k}"] = [f"c{k + 1}"] if k + 1 < len(lengths) else []
        p = p + length * u
    return raw, succ


def both(raw, position, direction, successors=None, spacing=5.0, min_side_offset=1.0, **kw):
    """LaneIndex and the reference on the same resampled lanes; they must agree. Returns the result.
    min_side_offset=1 keeps a chain's next chunk (on the middle line) from being taken as the right lane."""
    kw["min_side_offset"] = min_side_offset
    index = LaneIndex(raw, successors=successors, spacing=spacing)
    fast = index.select(np.asarray(position, float), np.asarray(direction, float), **kw)
    ref = select_lanes_with_reason(
        np.asarray(position, float),
        np.asarray(direction, float),
        index.resampled,
        spacing=spacing,
        successors=successors,
        **kw,
    )
    assert bench.same_result(fast, ref), (fast, ref)
    return ref


def gaps(points: np.ndarray) -> np.ndarray:
    return np.linalg.norm(np.diff(points, axis=0), axis=1)


# ---- the polyline helper ----
def test_resample_polyline_known_answers():
    pts = np.array([[0.0, 0.0], [3.0, 0.0], [3.0, 4.0], [10.0, 4.0]])  # 3 + 4 + 7 = 14 m
    np.testing.assert_allclose(arc_length(pts), [0, 3, 7, 14])
    np.testing.assert_allclose(resample_polyline(pts, 5.0, 4), [[0, 0], [3, 2], [6, 4], [10, 4]], atol=1e-12)
    np.testing.assert_array_equal(resample_polyline(pts, 5.0, 1), [[0, 0]])


# ---- collinear chunks, 23 m is not a multiple of 5 ----
@pytest.mark.parametrize("deg", [0.0, 37.0])
@pytest.mark.parametrize("extension", ["geometric", "graph"])
@pytest.mark.parametrize("lengths, ids", [([23, 70], ("c0", "c1")), ([23, 60, 40], ("c0", "c1", "c2"))])
def test_collinear_join_is_exactly_5m(lengths, ids, extension, deg):
    raw, succ = chain(lengths, [deg] * len(lengths))
    u = np.array([np.cos(np.radians(deg)), np.sin(np.radians(deg))])
    sel, reason = both(raw, 0.5 * u, u, successors=succ, extension=extension)
    assert reason is None and sel.lane_ids[1] == ids
    mid = sel.points[1]
    assert mid.shape == (18, 2)
    np.testing.assert_allclose(mid[0], [0, 0], atol=1e-12)  # the nearest point first
    np.testing.assert_allclose(gaps(mid), 5.0, atol=1e-6)  # the old code had a 3 m step at 20 -> 23
    np.testing.assert_allclose(np.linalg.norm(mid[-1] - mid[0]), 85.0, atol=1e-6)
    np.testing.assert_allclose(mid, 5.0 * np.arange(18)[:, None] * u, atol=1e-6)


def test_chunks_shorter_than_85m_in_total_cannot_be_extended():
    raw, succ = chain([23, 60], [0.0, 0.0])  # 0..20 and 23..83: only 83 m of lane ahead
    for extension in ("geometric", "graph"):
        assert both(raw, (0.5, 0.2), E, successors=succ, extension=extension) == (None, "extension_failed")
        sel, _ = both(raw, (0.5, 0.2), E, successors=succ, extension=extension, points_ahead=16)  # 80 m
        np.testing.assert_allclose(sel.points[1, :, 0], 5.0 * np.arange(17), atol=1e-9)


def test_agent_mid_chunk_and_other_spacing():
    raw, succ = chain([23, 80], [0.0, 0.0])  # 103 m: from l_a = (10, 0) the lane needs to reach 95 m
    sel, _ = both(raw, (11.0, 0.3), E, successors=succ)  # l_a = (10, 0)
    np.testing.assert_allclose(sel.points[1, :, 0], 10 + 5.0 * np.arange(18), atol=1e-9)
    sel, _ = both(raw, (0.5, 0.3), E, successors=succ, spacing=2.0, points_ahead=20)  # 22 = 11 * 2: joins at 22 -> 23
    np.testing.assert_allclose(sel.points[1, :, 0], 2.0 * np.arange(21), atol=1e-9)
    sel, _ = both(raw, (0.5, 0.3), E, successors=succ, points_ahead=0)
    np.testing.assert_allclose(sel.points[1], [[0, 0]], atol=1e-12)


# ---- joins at an angle: points follow the polyline at 5 m of arc length ----
def bend_expected(s: np.ndarray, corner: float, deg: float) -> np.ndarray:
    """Point at arc length s along (0, 0) -> (corner, 0), then on at heading deg."""
    u = np.array([np.cos(np.radians(deg)), np.sin(np.radians(deg))])
    s = s[:, None]
    return np.where(s <= corner, s * E, corner * E + (s - corner) * u)


@pytest.mark.parametrize("deg, extensions", [(90.0, ["graph"]), (45.0, ["geometric", "graph"])])
def test_join_at_an_angle_follows_the_polyline(deg, extensions):
    # the geometric rule discards the L's second chunk (all its points lie behind v = (25, 0)), so the
    # 90 degree L is checked with the lane graph and a 45 degree bend with both extensions
    raw, succ = chain([23, 100], [0.0, deg])
    for extension in extensions:
        sel, reason = both(raw, (0.5, 0.2), E, successors=succ, extension=extension)
        assert reason is None and sel.lane_ids[1] == ("c0", "c1")
        mid = sel.points[1]
        np.testing.assert_allclose(mid, bend_expected(5.0 * np.arange(18), 23.0, deg), atol=1e-9)
        poly = shapely.LineString(np.concatenate([raw["c0"], raw["c1"][1:]]))
        along = [poly.project(shapely.Point(p)) for p in mid]
        np.testing.assert_allclose(np.diff(along), 5.0, atol=1e-6)
        assert np.all(gaps(mid) <= 5.0 + 1e-9)  # the step across the corner is a chord


def test_missing_connector_gap_counts_as_polyline():
    raw = {"A": np.array([[0.0, 0.0], [23.0, 0.0]]), "B": np.array([[26.0, 0.0], [130.0, 0.0]])}  # 3 m gap
    sel, _ = both(raw, (0.5, 0.2), E, successors={"A": []})
    assert sel.lane_ids[1] == ("A", "B")
    np.testing.assert_allclose(sel.points[1, :, 0], 5.0 * np.arange(18), atol=1e-9)  # 20 -> 26 bridged


# ---- every selection on a synthetic city: points lie `spacing` apart along the stitched polyline ----
def stitched_polyline(index: LaneIndex, ids: tuple[str, ...], nearest: np.ndarray) -> np.ndarray:
    first = index.resampled[ids[0]]
    a = int(np.flatnonzero((first == nearest).all(1))[0])
    pieces = [first[a:]]
    for prev, nxt in zip(ids[:-1], ids[1:]):
        cand, last = index.resampled[nxt], index.resampled[prev][-1]
        skip = int(np.sum((cand[0] - last) ** 2) <= JOIN_TOL_M**2)
        pieces.append(cand[skip:])
    return np.concatenate(pieces)


@pytest.mark.parametrize("extension", ["geometric", "graph"])
def test_random_agents_points_are_on_the_stitched_polyline(extension):
    raw, succ = bench.make_grid_map(n_blocks=1, lanes_per_dir=2, seed=5)
    index = LaneIndex(raw, successors=succ)
    pos, vel = bench.random_agents(raw, 400, seed=6)
    checked = 0
    for p, v in zip(pos, vel):
        sel, _ = index.select(p, v, extension=extension)
        if sel is None:
            continue
        for k in np.flatnonzero(sel.mask):
            poly = stitched_polyline(index, sel.lane_ids[k], sel.nearest[k])
            want = shapely.get_coordinates(
                shapely.line_interpolate_point(shapely.LineString(poly), 5.0 * np.arange(18))
            )
            np.testing.assert_allclose(sel.points[k], want, atol=1e-6)
            np.testing.assert_array_equal(sel.points[k, 0], sel.nearest[k])
            checked += 1
    assert checked > 50
