"""NuScenesSource over the synthetic world: the tracks and lanes the generator wrote, and DataError cases."""

import json
import math
import shutil

import numpy as np
import pytest
from shapely.geometry import Point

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
