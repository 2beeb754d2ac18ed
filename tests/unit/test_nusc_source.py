"""NuScenesSource over the synthetic world: the tracks and lanes the generator wrote, and DataError cases; fault
injection (tests/faults.py): broken tables and map files end in one-line errors, broken records are dropped and
counted."""

import json
import math
import shutil

import numpy as np
import pytest
from faults import VERSION, datamodule, dropped, error, nusc, table, vehicle_annotations, write
from shapely.geometry import Point

from mtpp.data.samples import ProcessConfig, process_scene
from mtpp.data.split import random_split
from mtpp.domain import Scene
from mtpp.errors import DataError
from mtpp.sources import NuScenesSource


@pytest.fixture(scope="module")
def source(tiny_world):
    return NuScenesSource(tiny_world)


@pytest.fixture(scope="module")
def scenes(source):
    return list(source.scenes())


def _table(root, name):
    return json.loads((root / "v1.0-trainval" / f"{name}.json").read_text())


def test_scenes_match_written_tables(tiny_world, source, scenes):
    assert len(source) == source.num_scenes == len(scenes) == 3
    anns = _table(tiny_world, "sample_annotation")
    samples = {s["token"]: s for s in _table(tiny_world, "sample")}
    scene_of = {s["token"]: s["name"] for s in _table(tiny_world, "scene")}
    by_name = {s.name: s for s in scenes}
    starts = {}
    for s in samples.values():
        starts[s["scene_token"]] = min(starts.get(s["scene_token"], s["timestamp"]), s["timestamp"])
    checked = 0
    for a in anns:
        smp = samples[a["sample_token"]]
        sc = by_name[scene_of[smp["scene_token"]]]
        k = round((smp["timestamp"] - starts[smp["scene_token"]]) / 500_000)
        tr = sc.tracks[a["instance_token"]]
        assert tr.valid[k]
        assert np.abs(tr.xy[k] - a["translation"][:2]).max() < 1e-9
        w, _x, _y, z = a["rotation"]
        assert abs(math.remainder(tr.heading[k] - 2 * math.atan2(z, w), 2 * math.pi)) < 1e-9
        checked += 1
    assert checked == len(anns) == sum(t.valid.sum() for s in scenes for t in s.tracks.values())
    for sc in scenes:
        assert isinstance(sc, Scene) and sc.dt == 0.5 and sc.num_steps == 40
        assert np.allclose(sc.timestamps, np.arange(40) * 0.5)
        assert sc.map_name in ("boston-seaport", "singapore-onenorth")
        assert any(t.is_vehicle for t in sc.tracks.values())
        assert any(t.category == "human.pedestrian.adult" for t in sc.tracks.values())


def test_lanes_and_drivable(scenes):
    for sc in scenes:
        lg = sc.lanes
        assert len(lg) > 50
        with_succ = [t for t, s in lg.successors.items() if s]
        assert len(with_succ) > 0.7 * len(lg)
        for t in with_succ:
            line = lg.centerlines[t]
            assert line.ndim == 2 and line.shape[1] == 2
            assert np.all(np.linalg.norm(np.diff(line, axis=0), axis=1) > 1e-6)  # no duplicated points
            for o in lg.successors[t]:
                assert t in lg.predecessors[o]
                assert np.linalg.norm(lg.centerlines[o][0] - line[-1]) < 1e-3
        inside = [
            sc.drivable.contains(Point(*tr.xy[k]))
            for tr in sc.tracks.values()
            if tr.is_vehicle
            for k in np.flatnonzero(tr.valid)
        ]
        assert np.mean(inside) > 0.99


def test_lane_polygons_and_scene_filter(tiny_world, source):
    name = source.scene_names()[1]
    src = NuScenesSource(tiny_world, scenes=[name], lane_polygons=True)
    (sc,) = list(src.scenes())
    assert sc.name == name and sc.lanes.polygons and set(sc.lanes.polygons) <= set(sc.lanes.centerlines)
    with pytest.raises(DataError, match="scene-9999"):
        NuScenesSource(tiny_world, scenes=["scene-9999"])


def _copy(tiny_world, tmp_path):
    dst = tmp_path / "copy"
    shutil.copytree(tiny_world, dst)
    return dst


def test_data_errors(tiny_world, tmp_path):
    with pytest.raises(DataError, match="does not exist"):
        NuScenesSource(tmp_path / "nowhere")
    with pytest.raises(DataError, match="v1.0-mini"):
        NuScenesSource(tiny_world, version="v1.0-mini")
    root = _copy(tiny_world, tmp_path)
    (root / "maps" / "expansion" / "boston-seaport.json").unlink()
    src = NuScenesSource(root)
    with pytest.raises(DataError, match=r"boston-seaport\.json"):
        list(src.scenes())
    (root / "v1.0-trainval" / "instance.json").write_text("[{")
    with pytest.raises(DataError, match=r"instance\.json: invalid JSON"):
        NuScenesSource(root)
    (root / "v1.0-trainval" / "instance.json").unlink()
    with pytest.raises(DataError, match=r"instance\.json"):
        NuScenesSource(root)


def test_outdated_map_version(tiny_world, tmp_path):
    root = _copy(tiny_world, tmp_path)
    for name in ("boston-seaport", "singapore-onenorth"):
        f = root / "maps" / "expansion" / f"{name}.json"
        data = json.loads(f.read_text())
        data["version"] = "1.0"
        f.write_text(json.dumps(data))
    with pytest.raises(DataError, match=r"expansion/.*\.json.*outdated"):
        list(NuScenesSource(root).scenes())


# ---- nuScenes tables: errors -----------------------------------------------------------------------------
def missing_table(world):
    (world / VERSION / "visibility.json").unlink()
    return "visibility.json", "missing"


def invalid_json_table(content):
    def breaks(world):
        (world / VERSION / "sample.json").write_text(content)
        return ("sample.json",)

    return breaks


def dangling_instance_token(world):
    anns = table(world, "sample_annotation")
    anns[5]["instance_token"] = "deadbeef"
    write(world, "sample_annotation", anns)
    return "sample_annotation.json", anns[5]["token"], "instance_token", "deadbeef"


def dangling_log_token(world):
    scenes = table(world, "scene")
    scenes[1]["log_token"] = "deadbeef"
    write(world, "scene", scenes)
    return "scene.json", "log_token", "deadbeef"


def duplicate_tokens(name):
    def breaks(world):
        rows = table(world, name)
        rows.append(dict(rows[3]))
        write(world, name, rows)
        return f"{name}.json", "duplicate token", rows[3]["token"]

    return breaks


def scene_name_twice(world):
    scenes = table(world, "scene")
    scenes[2]["name"] = scenes[0]["name"]
    write(world, "scene", scenes)
    return "scene.json", repr(scenes[0]["name"]), "used by 2 scenes", "unique"


# case -> a function that breaks the world's tables and returns the names the error must hold
TABLE_FAULTS = {
    "missing table file": missing_table,
    "invalid JSON table (truncated)": invalid_json_table('[{"token": "a", '),
    "invalid JSON table (dict, not list)": invalid_json_table('{"token": "not a list"}'),
    "dangling token (sample_annotation.instance_token)": dangling_instance_token,
    "dangling token (scene.log_token)": dangling_log_token,
    "duplicate token (sample_annotation)": duplicate_tokens("sample_annotation"),
    "duplicate token (instance)": duplicate_tokens("instance"),
    "scene name used twice": scene_name_twice,
}


@pytest.mark.parametrize("case", TABLE_FAULTS)
def test_broken_table(world, case):
    names = TABLE_FAULTS[case](world)
    with pytest.raises(DataError) as e:
        NuScenesSource(world)
    error(case, e, *names)


# ---- map expansion: errors -------------------------------------------------------------------------------
def missing_map_expansion(world):
    (world / "maps" / "expansion" / "boston-seaport.json").unlink()
    return "boston-seaport.json", "missing"


def wrong_map_version(world):
    f = world / "maps" / "expansion" / "singapore-onenorth.json"
    data = json.loads(f.read_text())
    data["version"] = "1.0"
    f.write_text(json.dumps(data))
    return "singapore-onenorth.json", "outdated"


MAP_FAULTS = {"missing map expansion file": missing_map_expansion, "wrong map version": wrong_map_version}


@pytest.mark.parametrize("case", MAP_FAULTS)
def test_broken_map_expansion(world, case):
    names = MAP_FAULTS[case](world)
    with pytest.raises(DataError) as e:
        list(NuScenesSource(world).scenes())
    error(case, e, *names)


# ---- nuScenes per-record faults: dropped and counted -----------------------------------------------------
def test_nan_inf_translation_counted(world, tiny_world, tmp_path):
    anns = {a["token"]: a for a in table(world, "sample_annotation")}
    bad = vehicle_annotations(world)[:3]
    for a, value in zip(bad, [float("nan"), float("inf"), None]):
        anns[a["token"]]["translation"][0] = value
    write(world, "sample_annotation", list(anns.values()))
    clean = {s.name: len(s.lanes) for s in NuScenesSource(tiny_world).scenes()}
    assert {s.name: len(s.lanes) for s in NuScenesSource(world).scenes()} == clean  # map window not emptied
    dropped("NaN / inf / null translation", datamodule(nusc(world), tmp_path), points_not_finite=3)


def test_broken_annotation_chain_ignored(world, tiny_world, tmp_path, caplog):
    anns = table(world, "sample_annotation")
    mid = {a["token"] for a in vehicle_annotations(world)[:20]}
    for a in anns:
        if a["token"] in mid:
            a["next"] = "deadbeef"  # points to nothing
    write(world, "sample_annotation", anns)
    samples = table(world, "sample")
    samples[10]["next"] = ""  # the sample chain is cut too
    write(world, "sample", samples)
    broken = {s.name: s for s in NuScenesSource(world).scenes()}
    assert "dangling prev/next" in caplog.text
    for s in NuScenesSource(tiny_world).scenes():  # tracks come from instance + sample order, not pointers
        assert broken[s.name].num_steps == s.num_steps
        for k, t in s.tracks.items():
            np.testing.assert_array_equal(broken[s.name].tracks[k].xy, t.xy)
    dm = datamodule(nusc(world), tmp_path)
    dropped("broken prev/next chain (ignored: tracks by instance + timestamp)", dm, tracks_vehicle=1)


def test_cut_track_drops_windows(world, tiny_world, tmp_path):
    victim = vehicle_annotations(world)[0]
    write(world, "sample_annotation", [a for a in table(world, "sample_annotation") if a["token"] != victim["token"]])
    cfg = ProcessConfig()
    clean = sum(process_scene(s, cfg)[2]["candidates"] for s in NuScenesSource(tiny_world).scenes())
    cut = sum(process_scene(s, cfg)[2]["candidates"] for s in NuScenesSource(world).scenes())
    assert cut < clean  # the windows through the gap are gone, the rest of the track is kept
    dropped("chain cut (an annotation missing mid-track)", datamodule(nusc(world), tmp_path), candidates=1)


def test_zero_length_arcline_counted(world, tmp_path):
    f = world / "maps" / "expansion" / "boston-seaport.json"
    data = json.loads(f.read_text())
    for token in list(data["arcline_path_3"])[:10]:
        for arc in data["arcline_path_3"][token]:
            arc["segment_length"] = [0.0, 0.0, 0.0]  # discretizes to one repeated point
    f.write_text(json.dumps(data))
    dropped("lane with < 2 points (zero-length arcline)", datamodule(nusc(world), tmp_path), lanes_unusable=1)


def test_empty_arcline_list_counted(world, tmp_path):
    f = world / "maps" / "expansion" / "boston-seaport.json"
    data = json.loads(f.read_text())
    for token in list(data["arcline_path_3"])[:10]:
        data["arcline_path_3"][token] = []
    f.write_text(json.dumps(data))
    dm = datamodule(nusc(world), tmp_path)
    assert dm.report["lanes_unusable"] >= 1


def test_scene_without_vehicles(world, tmp_path):
    cats = {c["name"]: c["token"] for c in table(world, "category")}
    names = [s["name"] for s in table(world, "scene")]
    victim = random_split(names, (0.8, 0.1, 0.1), 0)["test"][0]  # a test scene: training goes on
    scene0 = next(s for s in table(world, "scene") if s["name"] == victim)
    in_scene0 = {s["token"] for s in table(world, "sample") if s["scene_token"] == scene0["token"]}
    insts = {a["instance_token"] for a in table(world, "sample_annotation") if a["sample_token"] in in_scene0}
    rows = table(world, "instance")
    for r in rows:
        if r["token"] in insts:
            r["category_token"] = cats["human.pedestrian.adult"]
    write(world, "instance", rows)
    (sc,) = NuScenesSource(world, scenes=[scene0["name"]]).scenes()
    _, _, counts = process_scene(sc, ProcessConfig())
    assert counts["tracks_vehicle"] == 0 and counts["kept"] == 0 and counts["tracks_not_vehicle"] == len(insts)
    dropped("scene with no vehicles", datamodule(nusc(world), tmp_path), tracks_not_vehicle=len(insts), scenes=3)


@pytest.mark.parametrize("unit,scale", [("seconds", 1e-6), ("milliseconds", 1e-3), ("nanoseconds", 1e3)])
def test_timestamps_not_in_microseconds(world, unit, scale):
    """Fault injection: timestamps in another unit are named at the source, not as an empty split later on."""
    samples = table(world, "sample")
    for s in samples:
        s["timestamp"] = s["timestamp"] * scale
    write(world, "sample", samples)
    with pytest.raises(DataError) as e:
        list(NuScenesSource(world).scenes())
    error(f"timestamps in {unit}", e, "sample.json", "microseconds", f"these look like {unit}")


def test_dataroot_that_is_a_file(world):
    f = world / VERSION / "scene.json"
    with pytest.raises(DataError) as e:
        NuScenesSource(f)
    error("dataroot is a file", e, "scene.json", "is a file, not a folder")
    with pytest.raises(DataError) as e:
        NuScenesSource(world, version=f"{VERSION}/scene.json")
    error("version is a file", e, "scene.json", "is a file, not a folder")
