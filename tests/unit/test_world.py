"""The synthetic world, read back through the real nuScenes devkit."""

import hashlib
import json
import math
import re
from pathlib import Path

import numpy as np
import pytest

from mtpp.world import MAP_NAMES, ensure_world, generate_world
from mtpp.world.roads import build_town
from mtpp.world.traffic import Behaviour, simulate_scene
from mtpp.world.writer import CANVAS


@pytest.fixture(scope="module")
def nusc(tiny_world):
    from nuscenes import NuScenes

    return NuScenes("v1.0-trainval", str(tiny_world), verbose=False)


@pytest.fixture(scope="module")
def maps(tiny_world):
    from nuscenes.map_expansion.map_api import NuScenesMap

    return {m: NuScenesMap(str(tiny_world), m) for m in ("boston-seaport", "singapore-onenorth")}


@pytest.fixture(scope="module")
def lanes(maps):
    """map -> (N, 3) discretised poses of all lanes + connectors, and token -> (n, 3)."""
    out = {}
    for m, nm in maps.items():
        toks = [r["token"] for r in nm.lane] + [r["token"] for r in nm.lane_connector]
        d = {t: np.asarray(v) for t, v in nm.discretize_lanes(toks, 0.5).items()}
        out[m] = (np.concatenate(list(d.values())), d)
    return out


def _ann_map(nusc, ann):
    return nusc.get("log", nusc.get("scene", nusc.get("sample", ann["sample_token"])["scene_token"])["log_token"])[
        "location"
    ]


def _attr(nusc, ann):
    return nusc.get("attribute", ann["attribute_tokens"][0])["name"]


def test_layout_and_tables(tiny_world, nusc):
    for m in MAP_NAMES:
        assert (tiny_world / "maps" / "expansion" / f"{m}.json").is_file()
    for rec in nusc.map:
        assert (tiny_world / rec["filename"]).is_file()
    from nuscenes.utils.splits import create_splits_scenes

    official = set(create_splits_scenes()["train"]) | set(create_splits_scenes()["val"])
    assert len(nusc.scene) == 3 and all(s["name"] in official for s in nusc.scene)
    for s in nusc.scene:
        ts = [nusc.get("sample", t)["timestamp"] for t in nusc.field2token("sample", "scene_token", s["token"])]
        assert len(ts) == 40 and set(np.diff(sorted(ts))) == {500_000}
    assert all(re.fullmatch(r"[0-9a-f]{32}", a["token"]) for a in nusc.sample_annotation)
    cats = {nusc.get("category", i["category_token"])["name"] for i in nusc.instance}
    assert {"vehicle.car", "human.pedestrian.adult"} <= cats


def test_predict_helper_and_split(tiny_world, nusc):
    from nuscenes.eval.prediction.splits import get_prediction_challenge_split
    from nuscenes.prediction import PredictHelper

    helper = PredictHelper(nusc)
    toks = [t for sp in ("train", "train_val", "val") for t in get_prediction_challenge_split(sp, str(tiny_world))]
    pred = json.loads((tiny_world / "maps" / "prediction" / "prediction_scenes.json").read_text())
    assert len(toks) == sum(len(v) for v in pred.values()) > 100
    for tok in toks[::25]:
        inst, sample = tok.split("_")
        fut = helper.get_future_for_agent(inst, sample, 6, in_agent_frame=False)
        assert fut.shape == (12, 2)
        ann = helper.get_sample_annotation(inst, sample)
        assert nusc.get("category", nusc.get("instance", inst)["category_token"])["name"].startswith("vehicle.")
        assert _attr(nusc, ann) != "vehicle.parked"
        assert np.linalg.norm(fut[0] - ann["translation"][:2]) < 11.0  # <= 20 m/s * 0.5 s + noise


def test_map_api(nusc, maps, lanes):
    from nuscenes.map_expansion import arcline_path_utils

    ann = next(a for a in nusc.sample_annotation if _attr(nusc, a) == "vehicle.moving")
    nm = maps[_ann_map(nusc, ann)]
    x, y = ann["translation"][:2]
    rec = nm.get_records_in_radius(x, y, 30, ["lane", "lane_connector"])
    assert rec["lane"] and rec["lane_connector"] is not None
    closest = nm.get_closest_lane(x, y, radius=3)
    assert closest in rec["lane"] + rec["lane_connector"]
    poses = nm.discretize_lanes([closest], 1.0)[closest]
    assert min(math.hypot(px - x, py - y) for px, py, _ in poses) < 2.5
    # every outgoing lane starts where its predecessor ends; connectivity is symmetric
    _all, by_tok = lanes[_ann_map(nusc, ann)]
    n_out = 0
    for t, p in by_tok.items():
        for o in nm.get_outgoing_lane_ids(t):
            assert t in nm.get_incoming_lane_ids(o)
            assert np.linalg.norm(by_tok[o][0, :2] - p[-1, :2]) < 1e-3
            n_out += 1
    assert n_out > len(by_tok) * 0.9
    path = nm.get_arcline_path(closest)
    assert (
        abs(
            arcline_path_utils.length_of_lane(path)
            - sum(
                np.linalg.norm(
                    np.diff(np.asarray(arcline_path_utils.discretize_lane(path, 0.1))[:, :2], axis=0), axis=1
                )
            )
        )
        < 0.05
    )
    m = nm.get_map_mask((x + 0.0013, y, 60, 60), 0, ["drivable_area", "lane"], canvas_size=(120, 120))
    assert m.shape == (2, 120, 120) and m[0].mean() > 0.2


def test_lane_structure(maps, lanes):
    from nuscenes.map_expansion import arcline_path_utils

    nm = maps["boston-seaport"]
    lengths = np.array([arcline_path_utils.length_of_lane(nm.arcline_path_3[r["token"]]) for r in nm.lane])
    assert np.mean((lengths >= 20) & (lengths <= 60)) > 0.9
    _all, by_tok = lanes["boston-seaport"]
    mids = np.array([by_tok[r["token"]][len(by_tok[r["token"]]) // 2] for r in nm.lane])
    d = np.hypot(mids[:, None, 0] - mids[None, :, 0], mids[:, None, 1] - mids[None, :, 1])
    dyaw = np.abs((mids[:, None, 2] - mids[None, :, 2] + np.pi) % (2 * np.pi) - np.pi)
    opposite = (d < 9) & (dyaw > np.pi - 0.15)
    same_dir = (d > 2.5) & (d < 5) & (dyaw < 0.15)  # multi-lane: a parallel same-direction neighbour
    assert opposite.any(axis=1).mean() > 0.8
    assert same_dir.any()
    shapes = {p["shape"] for arcs in nm.arcline_path_3.values() for p in arcs}
    assert {"LSR", "LSL", "RSR"} <= shapes  # straights, left and right arcs
    for m in ("singapore-hollandvillage", "singapore-queenstown"):
        from nuscenes.map_expansion.map_api import NuScenesMap

        assert NuScenesMap(str(Path(nm.dataroot)), m).get_closest_lane(100.0, 100.0) == ""


def test_agents_relative_to_lanes(nusc, lanes):
    moving, parked, ped = [], [], 0
    for a in nusc.sample_annotation:
        att = _attr(nusc, a)
        pts = lanes[_ann_map(nusc, a)][0]
        dist = np.min(np.hypot(pts[:, 0] - a["translation"][0], pts[:, 1] - a["translation"][1]))
        if att == "vehicle.moving":
            moving.append(dist)
        elif att == "vehicle.parked":
            parked.append(dist)
        elif a["category_name"] == "human.pedestrian.adult":
            ped += 1
            assert dist > 3.0  # on the sidewalk
        cx, cy = CANVAS[_ann_map(nusc, a)]
        assert 0 < a["translation"][0] < cx and 0 < a["translation"][1] < cy
    moving = np.array(moving)
    assert np.mean(moving < 2.0) > 0.97  # some drive connectors left out of the map
    assert parked and min(parked) > 1.3  # the strip (>= 3 m), or the lane edge (1.5-2 m: world.parked_on_lane)
    assert ped > 0


def test_turn_ratio_follows_config():
    """The planned turns per straight crossing follow turn_ratio where a junction offers both; junctions without a
    straight movement (T junctions) add turns to both ratios alike, so the measured ratios differ as the planned."""
    town = build_town("boston-seaport", CANVAS["boston-seaport"], np.random.default_rng(3), nx=4, ny=3)
    measured = {}
    for ratio in (1 / 6, 0.5):
        turns = straights = 0
        for seed in range(6):
            sim = simulate_scene(
                town, np.random.default_rng(seed), num_keyframes=20, behaviour=Behaviour(density=20.0, turn_ratio=ratio)
            )
            turns, straights = turns + sim.turns, straights + sim.straights
        measured[ratio] = turns / straights
        assert ratio <= measured[ratio] < ratio + 0.08  # forced turns only add
    assert abs(measured[0.5] - measured[1 / 6] - (0.5 - 1 / 6)) < 0.1 * (0.5 - 1 / 6)


def _hashes(root: Path) -> dict:
    return {
        str(p.relative_to(root)): hashlib.md5(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


def test_deterministic_and_ensure_world(tmp_path):
    params = dict(scenes=1, seed=5, grid=(3, 3), maps=("boston-seaport",), keyframes=20)
    a = generate_world(tmp_path / "a", **params)
    generate_world(tmp_path / "b", **params)
    assert _hashes(tmp_path / "a") == _hashes(tmp_path / "b")
    assert a["scenes"] == 1 and a["lanes"] > 0 and a["agent_samples"] > 0

    root = tmp_path / "cache"
    first = ensure_world(root, **params)
    assert (first / "_COMPLETE").is_file() and _hashes(first).keys() - {"_COMPLETE"} == _hashes(tmp_path / "a").keys()
    stamp = (first / "_COMPLETE").stat().st_mtime_ns
    assert ensure_world(root, **params) == first and (first / "_COMPLETE").stat().st_mtime_ns == stamp
    (first / "_COMPLETE").unlink()
    (first / "v1.0-trainval" / "scene.json").unlink()  # a half-written folder
    assert ensure_world(root, **params) == first
    assert (first / "_COMPLETE").is_file() and (first / "v1.0-trainval" / "scene.json").is_file()
    assert ensure_world(root, **dict(params, seed=6)) != first
    assert not list(root.glob(".*tmp*"))


def test_driving_ego_moves_with_the_traffic_and_is_not_annotated():
    town = build_town("boston-seaport", CANVAS["boston-seaport"], np.random.default_rng(3), nx=4, ny=3)
    standing = simulate_scene(town, np.random.default_rng(1), num_keyframes=20, behaviour=Behaviour(ego_driving=0.0))
    assert np.ptp(standing.ego[:, :2], axis=0).max() == 0.0  # a static ego point
    sim = simulate_scene(town, np.random.default_rng(1), num_keyframes=20, behaviour=Behaviour(ego_driving=1.0))
    path = np.linalg.norm(np.diff(sim.ego[:, :2], axis=0), axis=1).sum()  # m driven in 9.5 s
    assert path > 10.0
    # the ego car is taken out of the annotations: no vehicle box sits on the ego at every keyframe
    full = [a for a in sim.agents if a.category.startswith("vehicle.") and a.first == 0 and len(a.xy) == 20]
    assert all(np.linalg.norm(a.xy - sim.ego[:, :2], axis=1).min() > 0.5 for a in full)
    # agents are seen from where the ego is at each keyframe, not from where it started
    for a in sim.agents:
        ego_xy = sim.ego[a.first : a.first + len(a.xy), :2]
        assert np.linalg.norm(a.xy - ego_xy, axis=1).max() < 90.0 + 1.0


def test_block_length_sets_the_street_grid():
    short = build_town("boston-seaport", CANVAS["boston-seaport"], np.random.default_rng(3), nx=4, ny=3)
    long = build_town(
        "boston-seaport", CANVAS["boston-seaport"], np.random.default_rng(3), nx=4, ny=3, block=(230.0, 260.0)
    )
    between = [np.linalg.norm(j.center - short.junctions[0].center) for j in short.junctions[1:]]
    between_long = [np.linalg.norm(j.center - long.junctions[0].center) for j in long.junctions[1:]]
    assert min(between_long) > 1.3 * min(between) and min(between_long) >= 230.0 * 105.0 / 115.0 - 1.0


def test_new_knobs_at_their_defaults_keep_the_world_key(tmp_path):
    """A knob added after generator version 2, set to its version-2 value (its default), stays out of the key: the
    default world keeps the folder name it had at commit f1aab31, before the knobs, given explicitly or not."""
    from mtpp.world import world_folder

    v2 = {"block": [115.0, 165.0], "curve_accel": 1.8, "turn_accel": 1.8, "approach_decel": 1.5}
    base = world_folder(tmp_path, scenes=2, **v2)
    assert base.name == "world-4a1a40fc7a" and world_folder(tmp_path, **v2).name == "world-67e08cd1ad"
    assert world_folder(tmp_path, scenes=2, **v2, ego_driving=0.0, arterial_green=0.5, side_speed=1.0) == base
    assert world_folder(tmp_path, scenes=2) == base  # the defaults are generator v2's
    assert world_folder(tmp_path, scenes=2, curve_accel=3.0, turn_accel=1.5, approach_decel=1.0) != base
    assert world_folder(tmp_path, scenes=2, **v2, ego_driving=0.5) != base
    assert world_folder(tmp_path, scenes=2, **{**v2, "block": (150.0, 200.0)}) != base
