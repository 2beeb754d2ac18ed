"""Lane processing on hand-built geometry with known answers, and LaneIndex against the reference."""

from __future__ import annotations

import dataclasses
import importlib.util
from pathlib import Path

import numpy as np
import pytest
import shapely

from mtpp.data.lane_geometry import resample_centerline, resample_lanes
from mtpp.data.lane_index import LaneIndex
from mtpp.data.lanes_reference import select_lanes, select_lanes_with_reason
from mtpp.errors import ConfigError, DataError

_BENCH = Path(__file__).resolve().parents[2] / "benchmarks" / "bench_lanes.py"
_spec = importlib.util.spec_from_file_location("bench_lanes", _BENCH)
bench = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(bench)

E = np.array([1.0, 0.0])  # heading +x
W = np.array([-1.0, 0.0])


def line(x0: float, y0: float, x1: float, y1: float, step: float = 1.0) -> np.ndarray:
    """A straight raw centreline from (x0, y0) to (x1, y1), points about `step` apart."""
    n = max(1, int(round(np.hypot(x1 - x0, y1 - y0) / step)))
    t = np.linspace(0.0, 1.0, n + 1)[:, None]
    return np.array([x0, y0]) + t * np.array([x1 - x0, y1 - y0])


def rotate(lanes: dict[str, np.ndarray], deg: float) -> dict[str, np.ndarray]:
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    return {k: v @ np.array([[c, -s], [s, c]]).T for k, v in lanes.items()}


def both(raw, position, direction, successors=None, **kw):
    """Run LaneIndex and the reference on the same resampled lanes; they must agree. Returns the result."""
    index = LaneIndex(raw, successors=successors)
    fast = index.select(np.asarray(position, float), np.asarray(direction, float), **kw)
    ref = select_lanes_with_reason(
        np.asarray(position, float), np.asarray(direction, float), index.resampled, successors=successors, **kw
    )
    assert bench.same_result(fast, ref), (fast, ref)
    return ref


# ---- resampling ----
def test_resample_spacing_and_endpoints():
    np.testing.assert_allclose(resample_centerline(line(0, 0, 23, 0))[:, 0], [0, 5, 10, 15, 20], atol=1e-12)
    full = resample_centerline(line(0, 0, 30, 0))
    assert len(full) == 7 and np.allclose(full[-1], [30, 0])
    short = resample_centerline(np.array([[0.0, 0.0], [1.0, 1.0], [3.0, 0.0]]))
    np.testing.assert_array_equal(short, [[0, 0], [3, 0]])
    arc = 20.0 * np.stack([np.cos(np.linspace(0, np.pi / 2, 200)), np.sin(np.linspace(0, np.pi / 2, 200))], 1)
    res = resample_centerline(arc)
    along = [shapely.LineString(arc).project(shapely.Point(p)) for p in res]
    np.testing.assert_allclose(along, 5.0 * np.arange(7), atol=1e-9)  # 31.4 m -> 0..30


def test_unusable_lanes_are_skipped_and_reported():
    with pytest.raises(DataError):
        resample_centerline(np.array([[1.0, 1.0], [1.0, 1.0]]))
    lanes, skipped = resample_lanes(
        {
            "ok": line(0, 0, 10, 0),
            "dot": np.ones((3, 2)),
            "one": np.zeros((1, 2)),
            "nan": np.array([[0.0, 0.0], [np.nan, 1.0]]),
        }
    )
    assert list(lanes) == ["ok"] and skipped == ("dot", "nan", "one")
    assert LaneIndex({"ok": line(0, 0, 10, 0), "dot": np.ones((3, 2))}).skipped == ("dot",)


# ---- direction filtering ----
def test_opposite_direction_lane_is_removed():
    raw = {"A": line(0, 0, 200, 0), "B": line(200, 3.5, 0, 3.5)}
    sel, _ = both(raw, (50, 0.3), E)
    assert sel.lane_ids == (None, ("A",), None) and sel.mask.tolist() == [False, True, False]
    sel, _ = both(raw, (150, 3.2), W)  # the other way round: B is the middle lane, A is removed
    assert sel.lane_ids == (None, ("B",), None)
    assert both({"A": raw["A"]}, (50, 0.3), W) == (None, "no_lane_in_direction")


def test_stationary_agent_filters_nothing():
    raw = {"A": line(0, 0, 400, 0), "B": line(400, 3.5, 0, 3.5)}
    sel, _ = both(raw, (200, 0.3), (0.0, 0.0))
    assert sel.lane_ids == (("B",), ("A",), None)


@pytest.mark.parametrize("deg, kept", [(29.0, True), (30.0, True), (31.0, False), (-29.0, True), (-31.0, False)])
def test_direction_threshold(deg, kept):
    u = np.array([np.cos(np.radians(deg)), np.sin(np.radians(deg))])
    raw = {"L": np.arange(-20, 21)[:, None] * 5.0 * u}
    sel, reason = both(raw, (0.0, 0.0), E)
    assert (sel is not None) == kept and reason == (None if kept else "no_lane_in_direction")


# ---- nearest three lanes ----
def test_nearest_lane_on_each_side_is_chosen():
    raw = {f"y{y:+.1f}": line(0, y, 200, y) for y in (-7.0, -3.5, 0.0, 3.5, 7.0)}
    sel, _ = both(raw, (20, 0.4), E)
    assert sel.lane_ids == (("y+3.5",), ("y+0.0",), ("y-3.5",)) and sel.mask.all()
    np.testing.assert_allclose(sel.nearest, [[20, 3.5], [20, 0], [20, -3.5]], atol=1e-9)
    np.testing.assert_allclose(sel.points[1, :, 0], 20 + 5.0 * np.arange(18), atol=1e-9)


def test_side_is_that_of_the_nearest_point_even_ahead_or_behind():
    raw = {f"y{y:+.1f}": line(0, y, 200, y) for y in (-3.5, 0.0, 3.5)}
    raw["ahead"] = line(130, 2.0, 300, 2.0)  # l_a = (130, 2): ahead of the agent, 2 m left of the line
    raw["behind"] = line(0, -2.5, 70, -2.5)  # l_a = (70, -2.5): behind, 2.5 m right
    sel, _ = both(raw, (100, 0.4), E, points_ahead=0)
    assert sel.lane_ids == (("ahead",), ("y+0.0",), ("behind",))
    np.testing.assert_allclose(sel.nearest[[0, 2]], [[130, 2.0], [70, -2.5]], atol=1e-9)


def test_missing_sides_are_padded_and_masked():
    sel, _ = both({"A": line(0, 0, 200, 0)}, (20, 0.4), E)
    assert sel.mask.tolist() == [False, True, False] and sel.points.shape == (3, 18, 2)
    assert not sel.points[[0, 2]].any() and not sel.nearest[[0, 2]].any()


def test_point_on_the_middle_line_goes_right_and_min_side_offset_excludes_it():
    raw = {"A": line(0, 0, 100, 0), "C": line(100, 0, 300, 0)}  # C: A's next chunk, exactly on the line
    sel, _ = both(raw, (70, 0.3), E)
    assert sel.lane_ids == (None, ("A", "C"), ("C",))  # the paper's rule picks the next chunk as a side
    np.testing.assert_allclose(sel.nearest[2], [100, 0], atol=1e-9)
    sel, _ = both(raw, (70, 0.3), E, min_side_offset=1.0)
    assert sel.lane_ids == (None, ("A", "C"), None)


# ---- on a lane ----
def test_off_lane_agent_is_dropped():
    raw = {"A": line(0, 0, 200, 0)}
    assert both(raw, (50, 3.0), E) == (None, "off_lane")  # parked 3 m from the centreline
    assert both(raw, (50, 1.9), E)[0] is not None
    assert both(raw, (52.5, 1.8), E)[0] is not None  # 3.1 m from the points, 1.8 m from the segment


# ---- lane extension ----
@pytest.mark.parametrize("deg", [0.0, 37.0])
@pytest.mark.parametrize("extension", ["geometric", "graph"])
def test_extension_across_chunk_joins(deg, extension):
    raw = rotate(
        {
            "A": line(0, 0, 30, 0),
            "B": line(30, 0, 55, 0),
            "C": line(55, 0, 80, 0),
            "D": line(80, 0, 105, 0),
            "E": line(105, 0, 130, 0),
        },
        deg,
    )
    succ = {"A": ["B"], "B": ["C"], "C": ["D"], "D": ["E"]}
    u = np.array([np.cos(np.radians(deg)), np.sin(np.radians(deg))])
    sel, _ = both(raw, 1.0 * u, u, successors=succ, extension=extension)
    assert sel.lane_ids[1] == ("A", "B", "C", "D")
    steps = np.linalg.norm(np.diff(sel.points[1], axis=0), axis=1)
    np.testing.assert_allclose(steps, 5.0, atol=1e-6)  # shared chunk endpoints are not duplicated
    np.testing.assert_allclose(sel.points[1, -1], 85.0 * u, atol=1e-6)


def test_extension_across_a_missing_connector():
    raw = {"A": line(0, 0, 30, 0), "B": line(33, 0, 130, 0)}  # 3 m gap and no successor link
    sel, _ = both(raw, (1, 0.2), E, successors={"A": []})
    assert sel.lane_ids[1] == ("A", "B")
    # the 3 m gap is a segment of the stitched polyline: points stay 5 m apart along it (was 30, 33, 38)
    np.testing.assert_allclose(sel.points[1, 6:9, 0], [30, 35, 40], atol=1e-9)
    assert both(raw, (1, 0.2), E, successors={"A": []}, extension="graph") == (None, "extension_failed")


def test_backward_candidate_is_discarded():
    raw = {"A": line(0, 0, 30, 0), "O": line(60, 0.8, -40, 0.8), "B": line(36.5, 0, 150, 0)}
    sel, _ = both(raw, (1, 0.2), E)  # O is nearest to v = (35, 0) but runs backwards
    assert sel.lane_ids[1] == ("A", "B")  # (B, on the middle line, is also the right lane)


@pytest.mark.parametrize("backtrack", [False, True])
def test_folding_candidate_is_discarded_with_a_join_angle(backtrack):
    # R (an oncoming lane's chunk, continued by Q) starts 20 m ahead of v = (35, 0) and runs back towards it:
    # every point is ahead, so the paper's rule takes it (nearest to v) and the lane input folds back; B
    # continues straight ahead, 2 m further from v
    raw = {"A": line(0, 0, 30, 0), "R": line(55.5, 0.5, 35.5, 0.5), "Q": line(35.5, 0.5, -100, 0.5)}
    raw["B"] = line(37, 0, 150, 0)
    paper, _ = both(raw, (1, 0.2), E, backtrack=backtrack)
    assert paper.lane_ids[1] == ("A", "R", "Q")
    assert (np.diff(paper.points[1, :, 0]) < 0).any()  # it turns back
    sel, _ = both(raw, (1, 0.2), E, backtrack=backtrack, max_join_angle_deg=90.0)
    assert sel.lane_ids[1] == ("A", "B")
    np.testing.assert_allclose(sel.points[1, :, 0], 5.0 * np.arange(18), atol=1e-6)  # l_a = (0, 0)
    # a join that turns by 60 degrees (a side lane starting 4 m to the left of v) passes 90 but not 45
    raw = {"A": line(0, 0, 30, 0), "L": line(32, 3.5, 150, 3.5)}
    assert both(raw, (1, 0.2), E, max_join_angle_deg=90.0)[0].lane_ids[1] == ("A", "L")
    assert both(raw, (1, 0.2), E, max_join_angle_deg=45.0) == (None, "extension_failed")
    with pytest.raises(ConfigError, match="max_join_angle_deg"):
        both(raw, (1, 0.2), E, max_join_angle_deg=0.0)


def test_all_candidates_discarded_drops_the_agent():
    assert both({"A": line(0, 0, 30, 0), "O": line(60, 0.8, -40, 0.8)}, (1, 0.2), E) == (None, "extension_failed")
    assert both({"A": line(0, 0, 30, 0), "F": line(50, 0, 150, 0)}, (1, 0.2), E) == (None, "extension_failed")


def test_side_lane_that_cannot_be_extended_drops_the_agent():
    raw = {"A": line(0, 0, 200, 0), "S": line(0, 3.5, 40, 3.5)}
    assert both(raw, (20, 0.3), E) == (None, "extension_failed")
    assert both(raw, (20, 0.3), E, points_ahead=3)[0].lane_ids == (("S",), ("A",), None)


def test_graph_takes_the_least_deviating_successor():
    raw = {"A": line(0, 0, 30, 0), "S": line(30, 0, 130, 0), "T": line(30, 0, 60, -100)}
    sel, _ = both(raw, (1, 0.2), E, successors={"A": ["T", "S"]}, extension="graph")
    assert sel.lane_ids[1] == ("A", "S")


def test_arguments_and_frozen_result():
    raw = {"A": line(0, 0, 200, 0)}
    with pytest.raises(ConfigError):
        select_lanes(np.zeros(2), E, raw, extension="graph")
    with pytest.raises(ConfigError):
        LaneIndex(raw).select(np.zeros(2), E, max_angle_deg=200.0)
    sel = select_lanes(np.array([20, 0.3]), E, LaneIndex(raw).resampled)
    with pytest.raises(dataclasses.FrozenInstanceError):
        sel.mask = None
    with pytest.raises(ValueError):
        sel.points[0, 0, 0] = 1.0


# ---- the fast path equals the reference ----
@pytest.mark.parametrize("extension", ["geometric", "graph"])
def test_lane_index_equals_reference_on_random_agents(extension):
    raw, succ = bench.make_grid_map(n_blocks=1, lanes_per_dir=2, seed=3)
    index = LaneIndex(raw, successors=succ)
    pos, vel = bench.random_agents(raw, 2000, seed=4)
    reasons = set()
    for k, (p, v) in enumerate(zip(pos, vel)):
        kw = dict(extension=extension, min_side_offset=1.5 if k % 4 == 0 else 0.0)
        kw.update(max_join_angle_deg=60.0 if k % 3 == 0 else 180.0, backtrack=k % 5 == 0)
        fast = index.select(p, v, **kw)
        ref = select_lanes_with_reason(p, v, index.resampled, successors=succ, **kw)
        assert bench.same_result(fast, ref), (k, fast, ref)
        reasons.add(ref[1])
    assert {None, "off_lane", "no_lane_in_direction"} <= reasons
