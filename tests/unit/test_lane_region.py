"""Keeping moving vehicles: the lane-region on-lane test, backtracking extension and masked side lanes, on
hand-built geometry with known answers; LaneIndex against the reference with these rules; the real scenes."""

from __future__ import annotations

import importlib.util
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
import shapely

from mtpp.data.lane_geometry import LaneRegion
from mtpp.data.lane_index import LaneIndex
from mtpp.data.lanes_reference import select_lanes_with_reason
from mtpp.data.samples import ProcessConfig, process_scene
from mtpp.errors import ConfigError

_BENCH = Path(__file__).resolve().parents[2] / "benchmarks" / "bench_lanes.py"
_spec = importlib.util.spec_from_file_location("bench_lanes", _BENCH)
bench = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(bench)

E = np.array([1.0, 0.0])  # heading +x
PAPER = dict(on_lane="centreline", backtrack=False, unextendable_side="drop")
NEW = dict(on_lane="region", moving_lane_distance=3.5, backtrack=True, unextendable_side="mask")
REAL = Path(__file__).parents[3] / "shared" / "data" / "nuscenes-mini-scenarionet"


def line(x0: float, y0: float, x1: float, y1: float, step: float = 1.0) -> np.ndarray:
    n = max(1, int(round(np.hypot(x1 - x0, y1 - y0) / step)))
    t = np.linspace(0.0, 1.0, n + 1)[:, None]
    return np.array([x0, y0]) + t * np.array([x1 - x0, y1 - y0])


def arc(cx: float, cy: float, r: float, a0: float, a1: float, n: int = 60) -> np.ndarray:
    a = np.linspace(a0, a1, n)
    return np.stack([cx + r * np.cos(a), cy + r * np.sin(a)], 1)


def both(raw, position, direction, successors=None, polygons=None, **kw):
    """LaneIndex and the reference on the same lanes and region; they must agree. Returns the result."""
    index = LaneIndex(raw, successors=successors, polygons=polygons)
    p, d = np.asarray(position, float), np.asarray(direction, float)
    fast = index.select(p, d, **kw)
    ref = select_lanes_with_reason(p, d, index.resampled, successors=successors, region=index.region, **kw)
    assert bench.same_result(fast, ref), (fast, ref)
    return ref


# ---- the on-lane test ----
def junction():
    """A lane A into a wide connector C (polygon 8 m wide, a junction box) into a long lane B."""
    raw = {"A": line(0, 0, 30, 0), "C": line(30, 0, 60, 0), "B": line(60, 0, 200, 0)}
    polys = {"C": shapely.box(30, -4, 60, 4), "A": shapely.box(0, -1.75, 30, 1.75)}
    return raw, polys


def test_agent_in_connector_polygon_beyond_tolerance_is_kept():
    raw, polys = junction()
    pos = (45.0, 3.0)  # 3 m from C's centreline (> 2 m), inside C's polygon, not moving
    assert both(raw, pos, E, polygons=polys, **PAPER) == (None, "off_lane")
    sel, reason = both(raw, pos, E, polygons=polys, min_side_offset=1.5, **NEW)
    assert reason is None and sel.lane_ids[1] == ("C", "B") and sel.mask.tolist() == [False, True, False]
    np.testing.assert_allclose(sel.points[1, :, 0], 45.0 + 5.0 * np.arange(18), atol=1e-9)  # 85 m ahead


def test_parked_car_off_every_lane_is_dropped():
    raw, polys = junction()
    for moving in (False, True):  # 6 m from every centreline, outside every polygon
        assert both(raw, (45.0, 6.0), E, polygons=polys, moving=moving, **NEW) == (None, "off_lane")
    # 3 m from a centreline, outside every polygon: kept only when moving (judged from its past by the caller)
    assert both(raw, (100.0, 3.0), E, polygons=polys, moving=False, **NEW) == (None, "off_lane")
    assert both(raw, (100.0, 3.0), E, polygons=polys, moving=True, **NEW)[1] is None
    assert both(raw, (100.0, 3.6), E, polygons=polys, moving=True, **NEW) == (None, "off_lane")


def test_curved_connector_uses_its_full_resolution_centreline():
    """A 14.8 m quarter circle (r = 9.4 m) resampled at 5 m keeps 0, 5, 10 m: its last 4.8 m are cut, so a
    car near the connector's end is > 2 m from the resampled line."""
    r, th = 9.4, 1.28  # radius, angle turned where the car is (12 m along the arc, 2.8 m before B)
    c = arc(30, r, r, -np.pi / 2, 0)  # (30, 0) heading +x -> (39.4, 9.4) heading +y
    raw = {"A": line(0, 0, 30, 0), "C": c, "B": line(30 + r, r, 30 + r, 150)}
    pos = np.array([30 + (r + 0.3) * np.sin(th), r - (r + 0.3) * np.cos(th)])  # 0.3 m outside the arc
    d = np.array([np.cos(th), np.sin(th)])
    resampled = LaneIndex(raw).resampled["C"]
    assert shapely.distance(shapely.Point(pos), shapely.LineString(resampled)) > 2.0
    assert shapely.distance(shapely.Point(pos), shapely.LineString(c)) < 0.31
    assert both(raw, pos, d, **PAPER) == (None, "off_lane")
    sel, reason = both(raw, pos, d, **NEW)
    assert reason is None and sel.lane_ids[1] == ("C", "B")  # the connector, extended onto B
    steps = np.hypot(*np.diff(sel.points[1], axis=0).T)  # 5 m along the stitched line; a chord at its corner
    assert np.all((steps > 4.9) & (steps < 5.0 + 1e-9)) and sel.points[1, -1, 1] > 80.0  # 85 m: up B


def test_region_without_polygons_and_arguments():
    region = LaneRegion({"A": line(0, 0, 10, 0), "dot": np.ones((3, 2))})
    assert region.num_polygons == 0
    assert region.contains(5, 1.9, 2.0) and not region.contains(5, 2.1, 2.0)
    with pytest.raises(ConfigError, match="LaneRegion"):
        select_lanes_with_reason(np.zeros(2), E, {"A": line(0, 0, 10, 0)}, on_lane="region")
    with pytest.raises(ConfigError, match="on_lane"):
        LaneIndex({"A": line(0, 0, 10, 0)}).select(np.zeros(2), E, on_lane="polygon")
    with pytest.raises(ConfigError, match="unextendable_side"):
        LaneIndex({"A": line(0, 0, 10, 0)}).select(np.zeros(2), E, unextendable_side="pad")
    with pytest.raises(ValueError, match="on_lane"):
        ProcessConfig(on_lane="polygon")
    with pytest.raises(ValueError, match="unextendable_side"):
        ProcessConfig(unextendable_side="keep")


# ---- extension ----
def test_backtracking_leaves_a_dead_end_for_the_next_candidate():
    # S is nearest to the virtual point (35, 0) but ends after 15 m (the map's edge); B also passes the rear test
    raw = {"A": line(0, 0, 30, 0), "S": line(35, 0, 50, 0), "B": line(34, 1.5, 200, 20)}
    assert both(raw, (1, 0.2), E, **PAPER) == (None, "extension_failed")
    sel, _ = both(raw, (1, 0.2), E, **NEW)
    assert sel.lane_ids[1] == ("A", "B")


def test_backtracking_falls_back_on_the_lane_graph():
    # a sharp right turn T fails the rear test (2 points behind the virtual point's line); only the graph knows it
    raw = {"A": line(0, 0, 30, 0), "S": line(30, 0, 50, 0), "T": np.array([[30, 0], [40, -10], [40, -150.0]])}
    succ = {"A": ["S", "T"], "S": [], "T": []}
    assert both(raw, (1, 0.2), E, successors=succ, **PAPER) == (None, "extension_failed")
    assert both(raw, (1, 0.2), E, successors=succ, **NEW)[0].lane_ids[1] == ("A", "T")
    assert both(raw, (1, 0.2), E, successors=succ, extension="graph", **NEW)[0].lane_ids[1] == ("A", "T")
    assert both(raw, (1, 0.2), E, successors=succ, extension="graph", **PAPER) == (None, "extension_failed")


def test_side_lane_that_cannot_be_extended_is_masked():
    raw = {"A": line(0, 0, 200, 0), "S": line(0, 3.5, 40, 3.5)}
    assert both(raw, (20, 0.3), E, **PAPER) == (None, "extension_failed")
    sel, reason = both(raw, (20, 0.3), E, **NEW)
    assert reason is None and sel.lane_ids == (None, ("A",), None) and sel.mask.tolist() == [False, True, False]
    # the middle lane still has to be extended
    assert both({"A": line(0, 0, 40, 0)}, (20, 0.3), E, **NEW) == (None, "extension_failed")


def test_lane_index_equals_reference_with_the_new_rules():
    raw, succ = bench.make_grid_map(n_blocks=1, lanes_per_dir=2, seed=3)
    polys = {
        k: shapely.buffer(shapely.LineString(v), 1.75, cap_style="flat")
        for i, (k, v) in enumerate(sorted(raw.items()))
        if i % 3
    }
    index = LaneIndex(raw, successors=succ, polygons=polys)
    pos, vel = bench.random_agents(raw, 1500, seed=5)
    reasons = Counter()
    for k, (p, v) in enumerate(zip(pos, vel)):
        kw = dict(
            NEW,
            moving=bool(k % 2),
            extension="graph" if k % 5 == 0 else "geometric",
            min_side_offset=1.5 if k % 4 == 0 else 0.0,
        )
        fast = index.select(p, v, **kw)
        ref = select_lanes_with_reason(p, v, index.resampled, successors=succ, region=index.region, **kw)
        assert bench.same_result(fast, ref), (k, fast, ref)
        reasons[ref[1]] += 1
    assert reasons[None] > 100 and reasons["off_lane"] > 10


# ---- the real scenes ----
@pytest.mark.skipif(not REAL.is_dir(), reason="shared ScenarioNet scenes not found")
def test_real_scenes_keep_more_moving_vehicles():
    from mtpp.sources.scenarionet import ScenarioNetSource

    paper = ProcessConfig(
        on_lane="centreline",
        extension_backtrack=False,
        unextendable_side="drop",
        max_join_angle_deg=180.0,
        raster_size=0,
    )
    new = ProcessConfig(raster_size=0)
    counts = {"paper": Counter(), "new": Counter()}
    for scene in ScenarioNetSource(REAL).scenes():
        for name, cfg in (("paper", paper), ("new", new)):
            counts[name].update(process_scene(scene, cfg)[2])
    p, n = counts["paper"], counts["new"]
    assert p["candidates"] == n["candidates"] == 1651
    assert p["kept"] + p["dropped_off_lane"] + p["dropped_extension_failed"] == p["candidates"]
    moving = lambda c: c["kept_moving"] + sum(v for k, v in c.items() if k.startswith("dropped_moving_"))  # noqa
    assert moving(p) == moving(n)  # the same moving candidates, differently kept
    assert n["kept_moving"] >= p["kept_moving"] + 80
    assert n["dropped_moving_off_lane"] < p["dropped_moving_off_lane"]
    assert n["dropped_moving_extension_failed"] < p["dropped_moving_extension_failed"]
    # parked cars stay dropped: the static off-lane drops barely change
    static_off = lambda c: c["dropped_off_lane"] - c["dropped_moving_off_lane"]  # noqa
    assert static_off(n) >= 0.95 * static_off(p)


@pytest.mark.skipif(not REAL.is_dir(), reason="shared ScenarioNet scenes not found")
def test_mtpp_data_prints_the_moving_drop_counts(capsys):
    from mtpp.report.summary import main

    main(["--source", "scenarionet", "--dataroot", str(REAL), "--process", "--paper-lanes"])
    out = {line.split()[0]: line.split()[1] for line in capsys.readouterr().out.splitlines()[-12:] if line[:2] == "  "}
    assert (out["kept"], out["dropped_off_lane"], out["dropped_extension_failed"]) == ("693", "821", "137")
    assert (out["dropped_moving_off_lane"], out["dropped_moving_extension_failed"]) == ("24", "96")


def folded_lanes(arrays: dict[str, np.ndarray]) -> int:
    """Samples with a lane input (of those that exist) that turns back: consecutive 5 m steps more than 90° apart."""
    steps = np.diff(arrays["lanes"].astype(np.float64), axis=2)  # (N, 3, P - 1, 2)
    dots = (steps[:, :, 1:] * steps[:, :, :-1]).sum(-1)  # (N, 3, P - 2)
    return int(((dots < 0).any(-1) & arrays["lane_mask"]).any(-1).sum())


@pytest.mark.skipif(not REAL.is_dir(), reason="shared ScenarioNet scenes not found")
def test_real_lane_inputs_never_fold_back():
    from mtpp.sources.scenarionet import ScenarioNetSource

    folded = Counter()
    for scene in ScenarioNetSource(REAL).scenes():
        for angle in (90.0, 180.0):  # the pipeline's join-angle test, and none (the paper's rule)
            arrays, _, counts = process_scene(scene, ProcessConfig(raster_size=0, max_join_angle_deg=angle))
            folded[angle] += folded_lanes(arrays)
            folded[f"kept {angle}"] += counts["kept"]
    assert folded[90.0] == 0
    assert folded[180.0] == 144 and folded["kept 180.0"] == 854  # 17 % of the samples without the test
    assert folded["kept 90.0"] == 821  # the rest had no continuation but the folding one
