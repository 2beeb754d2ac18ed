"""ScenarioNetSource on the 5 shared nuScenes-mini scenes, plus hand-made fake/broken pickles; fault injection
(tests/faults.py): untrusted or broken pickles end in one-line errors, unusable lanes are counted."""

from __future__ import annotations

import os
import pickle
from pathlib import Path

import numpy as np
import pytest
import shapely
from faults import SCENARIONET, datamodule, dump, error, fake_scenario, needs_scenarionet

from mtpp.data.samples import ProcessConfig, process_scene
from mtpp.errors import DataError
from mtpp.sources.scenarionet import EGO_CATEGORY, ScenarioNetSource, connect_lanes


def _data_dir() -> Path | None:
    shared = Path(__file__).parents[3] / "shared" / "data" / "nuscenes-mini-scenarionet"
    if shared.is_dir():
        return shared
    env = os.environ.get("MTPP_SCENARIONET_DIR")
    return Path(env) if env and Path(env).is_dir() else None


DATA = _data_dir()
needs_data = pytest.mark.skipif(
    DATA is None,
    reason="shared ScenarioNet nuScenes-mini scenes not found (../shared/data/nuscenes-mini-scenarionet "
    "or $MTPP_SCENARIONET_DIR)",
)


@pytest.fixture(scope="module")
def loaded():
    src = ScenarioNetSource(DATA)
    scenes = list(src.scenes())
    raws = {}
    for p in src.paths:
        with p.open("rb") as f:
            d = pickle.load(f)
        raws[d["metadata"]["scenario_id"]] = d
    return src, scenes, raws


@needs_data
def test_scenes_timeline_vehicles_lanes(loaded):
    src, scenes, _ = loaded
    assert len(scenes) == 5 and not src.skipped
    assert [s.name for s in scenes] == sorted(s.name for s in scenes)
    for s in scenes:
        assert 38 <= s.num_steps <= 41, s.name
        assert s.dt == pytest.approx(0.5)
        np.testing.assert_allclose(np.diff(s.timestamps), 0.5, atol=1e-6)
        assert s.timestamps[0] == 0.0
        assert s.map_name in {"singapore-onenorth", "boston-seaport", "singapore-queenstown"}
        vehicles = [t for t in s.tracks.values() if t.is_vehicle and t.category != EGO_CATEGORY]
        assert len(vehicles) >= 5, s.name
        assert s.tracks["ego"].category == EGO_CATEGORY and s.tracks["ego"].valid.all()
        assert len(s.lanes) > 50
        assert s.drivable is not None and s.drivable.area > 1000.0
        for t in s.tracks.values():
            assert t.xy.shape == (s.num_steps, 2) and t.valid.shape == (s.num_steps,)
            assert t.valid.dtype == bool and t.valid.any()
            assert np.isnan(t.xy[~t.valid]).all() and np.isfinite(t.xy[t.valid]).all()
        for line in s.lanes.centerlines.values():
            assert line.shape[1] == 2 and len(line) >= 2
            assert np.all(np.any(np.diff(line, axis=0) != 0, axis=1))


@needs_data
def test_positions_are_the_pickle_keyframes(loaded):
    _, scenes, raws = loaded
    for s in scenes:
        raw = raws[s.name]["tracks"]
        for tid, t in s.tracks.items():
            state = raw[tid]["state"]
            valid = state["valid"][::5].astype(bool)
            np.testing.assert_array_equal(t.valid, valid)
            np.testing.assert_array_equal(t.xy[valid], state["position"][::5, :2][valid])
            np.testing.assert_array_equal(t.heading[valid], state["heading"][::5][valid])
            meta_type = raw[tid]["metadata"]["type"]
            assert t.category == (EGO_CATEGORY if tid == "ego" else meta_type)


@needs_data
def test_connectivity_rebuilt(loaded):
    _, scenes, _ = loaded
    for s in scenes:
        lanes = s.lanes
        with_succ = sum(bool(v) for v in lanes.successors.values())
        assert with_succ >= 0.5 * len(lanes), s.name
        for a, succs in lanes.successors.items():
            for b in succs:
                assert b != a
                assert np.linalg.norm(lanes.centerlines[b][0] - lanes.centerlines[a][-1]) <= 0.5
                assert a in lanes.predecessors[b]
        assert lanes.polygons is not None and len(lanes.polygons) > 0


def test_connect_lanes_hand_built():
    lines = {
        "a": np.array([[0.0, 0.0], [10.0, 0.0]]),
        "b": np.array([[10.2, 0.0], [20.0, 0.0]]),  # continues a
        "c": np.array([[10.0, 0.3], [15.0, 5.0]]),  # branches off a
        "d": np.array([[10.0, 0.1], [0.0, 0.1]]),  # opposite direction: not a successor
        "e": np.array([[30.0, 0.0], [40.0, 0.0]]),  # far away
    }
    succ, pred = connect_lanes(lines, tol_m=0.5)
    assert sorted(succ["a"]) == ["b", "c"]
    assert succ["b"] == [] and pred["e"] == [] and pred["d"] == []
    assert pred["b"] == ["a"] and pred["c"] == ["a"]


def _fake_scenario(with_links: bool) -> dict:
    T = 11  # 10 Hz steps -> 3 keyframes
    pos = np.zeros((T, 3))
    pos[:, 0] = np.arange(T) * 1.0
    lane = {"type": "LANE_SURFACE_STREET", "polyline": [(0, 0, 0), (0, 0, 0), (10, 0, 0)]}
    lane2 = {"type": "LANE_SURFACE_STREET", "polyline": [(10, 0), (20, 0)]}
    if with_links:
        lane["exit_lanes"], lane2["entry_lanes"] = ["L2"], ["L1"]
    state = {"position": pos, "valid": np.ones(T), "heading": np.zeros(T)}
    road_line = {"type": "ROAD_LINE_SOLID_SINGLE_WHITE", "polyline": [(0, 1), (1, 1)]}
    return {
        "id": "fake",
        "metadata": {"sample_rate": 0.1, "ts": np.arange(T) * 0.1 + 5.0, "sdc_id": "car0"},
        "tracks": {
            "car0": {"type": "VEHICLE", "state": dict(state)},
            "ped": {"type": "PEDESTRIAN", "state": dict(state)},
        },
        "map_features": {"L1": lane, "L2": lane2, "line": road_line},
    }


def _dump(obj: object, path: Path) -> None:
    with path.open("wb") as f:
        pickle.dump(obj, f)


def test_fake_scenario_and_skipped_pickles(tmp_path: Path):
    sub = tmp_path / "sub"
    sub.mkdir()
    _dump(_fake_scenario(with_links=True), sub / "sd_fake.pkl")
    _dump({"sd_fake.pkl": {"id": "fake"}}, tmp_path / "dataset_summary.pkl")
    _dump(["not", "a", "dict"], tmp_path / "dataset_mapping.pkl")
    src = ScenarioNetSource(tmp_path)
    scenes = list(src.scenes())
    assert len(scenes) == 1
    s = scenes[0]
    assert s.name == "fake" and s.map_name == "unknown" and s.num_steps == 3
    np.testing.assert_allclose(s.timestamps, [0.0, 0.5, 1.0])
    np.testing.assert_array_equal(s.tracks["ped"].xy[:, 0], [0.0, 5.0, 10.0])
    assert s.tracks["car0"].category == EGO_CATEGORY
    assert s.tracks["ped"].category == "human.pedestrian.adult"
    assert len(s.lanes) == 2 and len(s.lanes.centerlines["L1"]) == 2  # duplicate point dropped
    assert s.lanes.successors["L1"] == ["L2"] and s.lanes.predecessors["L2"] == ["L1"]
    assert s.drivable is not None and s.drivable.contains(shapely.Point(5.0, 1.0))
    assert sorted(p.name for p, _ in src.skipped) == ["dataset_mapping.pkl", "dataset_summary.pkl"]
    assert all(reason for _, reason in src.skipped)


@needs_data
def test_shared_copy_with_non_scenario_pickle(tmp_path: Path):
    for p in sorted(DATA.glob("*.pkl"))[:2]:
        (tmp_path / p.name).symlink_to(p)
    _dump({"a": 1}, tmp_path / "dataset_summary.pkl")
    src = ScenarioNetSource(tmp_path)
    assert len(list(src.scenes())) == 2
    assert [(p.name, bool(r)) for p, r in src.skipped] == [("dataset_summary.pkl", True)]


def test_broken_scenario_raises_naming_file_and_key(tmp_path: Path):
    bad = _fake_scenario(with_links=False)
    del bad["map_features"]
    _dump(bad, tmp_path / "broken.pkl")
    with pytest.raises(DataError, match=r"broken\.pkl.*map_features"):
        list(ScenarioNetSource(tmp_path).scenes())

    bad = _fake_scenario(with_links=False)
    del bad["tracks"]["ped"]["state"]["valid"]
    _dump(bad, tmp_path / "broken.pkl")
    with pytest.raises(DataError, match=r"broken\.pkl.*tracks\.ped\.state\.valid"):
        list(ScenarioNetSource(tmp_path).scenes())

    (tmp_path / "broken.pkl").write_bytes(pickle.dumps(_fake_scenario(False))[:50])  # truncated
    with pytest.raises(DataError, match=r"broken\.pkl.*unpickle"):
        list(ScenarioNetSource(tmp_path).scenes())


def test_empty_and_missing_roots(tmp_path: Path):
    with pytest.raises(DataError, match="no ScenarioNet scenario pickles under"):
        ScenarioNetSource(tmp_path)
    with pytest.raises(DataError, match="does_not_exist"):
        ScenarioNetSource(tmp_path / "does_not_exist")
    _dump({"x": 1}, tmp_path / "dataset_summary.pkl")
    src = ScenarioNetSource(tmp_path)
    with pytest.raises(DataError, match="no ScenarioNet scenario pickles under"):
        list(src.scenes())
    assert len(src.skipped) == 1


def test_rebuilt_connectivity_without_links(tmp_path: Path):
    _dump(_fake_scenario(with_links=False), tmp_path / "s.pkl")
    s = next(ScenarioNetSource(tmp_path).scenes())
    assert s.lanes.successors == {"L1": ["L2"], "L2": []}


# ---- fault injection: broken and untrusted pickles -----------------------------------------------------
def missing_key(data: dict) -> tuple[str, ...]:
    del data["metadata"]["sample_rate"]
    return ("metadata.sample_rate",)


def foreign_class(data: dict) -> tuple[str, ...]:
    from collections import Counter

    data["metadata"]["extra"] = Counter(a=1)
    return ("collections.Counter",)


# case -> (file name, a function that breaks a fake scenario and returns the names the error must hold)
PICKLE_FAULTS = {
    "ScenarioNet pickle with a missing key": ("sd_broken.pkl", missing_key),
    "ScenarioNet pickle with a class outside the allow-list": ("sd_class.pkl", foreign_class),
}


@pytest.mark.parametrize("case", PICKLE_FAULTS)
def test_broken_pickle(tmp_path, case):
    name, breaks = PICKLE_FAULTS[case]
    data = fake_scenario()
    names = breaks(data)
    dump(data, tmp_path / name)
    with pytest.raises(DataError) as e:
        list(ScenarioNetSource(tmp_path).scenes())
    error(case, e, name, *names)


class RunsCode:
    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return os.system, (f"touch {self.marker}",)


def test_pickle_running_code_is_refused(tmp_path):
    marker = tmp_path / "pwned"
    data = fake_scenario()
    data["id"] = RunsCode(marker)
    dump(data, tmp_path / "sd_evil.pkl")
    with pytest.raises(DataError) as e:
        list(ScenarioNetSource(tmp_path).scenes())
    assert not marker.exists()  # the command never ran
    error("ScenarioNet pickle with code (__reduce__ -> os.system)", e, "sd_evil.pkl", "system", "refusing")


def test_scenarionet_other_format(tmp_path):
    dump({"sd_x.pkl": {"id": "x"}}, tmp_path / "dataset_summary.pkl")
    dump(["a", "list"], tmp_path / "dataset_mapping.pkl")
    src = ScenarioNetSource(tmp_path)
    with pytest.raises(DataError) as e:
        list(src.scenes())
    assert len(src.skipped) == 2  # each is skipped with a warning; none left is the error
    error("ScenarioNet pickles of another format only", e, str(tmp_path), "2 other pickles skipped")


@needs_scenarionet
def test_scenarionet_one_point_lane_counted(tmp_path):
    src_pkl = sorted(SCENARIONET.glob("*.pkl"))[0]
    data = pickle.loads(src_pkl.read_bytes())
    lanes = [k for k, v in data["map_features"].items() if str(v.get("type", "")).startswith("LANE")][:5]
    for k in lanes:
        data["map_features"][k]["polyline"] = data["map_features"][k]["polyline"][:1]
    dump(data, tmp_path / src_pkl.name)
    (sc,) = ScenarioNetSource(tmp_path).scenes()
    _, _, counts = process_scene(sc, ProcessConfig())
    assert counts["lanes_unusable"] == len(lanes) and counts["kept"] > 0


def test_scenarionet_without_lanes_has_no_samples(tmp_path):
    (tmp_path / "data").mkdir()
    for n in "abcd":
        dump({**fake_scenario(lanes=False), "id": n}, tmp_path / "data" / f"sd_{n}.pkl")
    with pytest.raises(DataError) as e:
        datamodule({"_target_": "mtpp.sources.scenarionet.ScenarioNetSource", "root": str(tmp_path / "data")}, tmp_path)
    error("ScenarioNet data without lanes", e, "no training samples", "report.json")


@needs_data
def test_scene_in_two_files_is_refused(tmp_path):
    """Fault injection: a copy of a scene in a subfolder would be read twice (its samples counted twice)."""
    first = sorted(DATA.glob("*.pkl"))[0]
    (tmp_path / first.name).symlink_to(first)
    (tmp_path / "copy").mkdir()
    (tmp_path / "copy" / first.name).symlink_to(first)
    with pytest.raises(DataError) as e:
        list(ScenarioNetSource(tmp_path).scenes())
    error("a scene in two files", e, "copy", first.name, "scene-0061", "also in", "keep one")


def test_root_that_is_a_file(tmp_path):
    dump(fake_scenario(), tmp_path / "sd_a.pkl")
    with pytest.raises(DataError) as e:
        ScenarioNetSource(tmp_path / "sd_a.pkl")
    error("ScenarioNet root is a file", e, "sd_a.pkl", "is a file, not a folder")
