"""Fault injection: break ONE thing of a valid input per case and check the one allowed outcome.

Every case ends either in
  "error":   a one-line DataError/ConfigError naming the file, record or key (and, through the real CLI,
             exit code 2 with that line on stderr and no traceback), or
  "dropped": a per-record fault whose record is dropped/ignored, counted in the processing report, while
             the run goes on without NaN in the cached arrays.
"""

from __future__ import annotations

import json
import pickle
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from mtpp.data.datamodule import MTPPDataModule
from mtpp.data.samples import ProcessConfig, process_scene
from mtpp.data.split import random_split
from mtpp.errors import ConfigError, DataError
from mtpp.sources import NuScenesSource
from mtpp.sources.scenarionet import ScenarioNetSource

ROOT = Path(__file__).resolve().parents[2]
VERSION = "v1.0-trainval"
SCENARIONET = ROOT.parent / "shared" / "data" / "nuscenes-mini-scenarionet"
needs_scenarionet = pytest.mark.skipif(
    not SCENARIONET.is_dir(), reason=f"shared ScenarioNet scenes not at {SCENARIONET}"
)


def error(case: str, exc: pytest.ExceptionInfo, *names: str) -> None:
    """Assert a one-line mtpp error naming every string in `names`."""
    msg = str(exc.value)
    assert isinstance(exc.value, (DataError, ConfigError)), type(exc.value)
    assert "\n" not in msg, msg
    for n in names:
        assert n in msg, f"{n!r} not in {msg!r}"


def dropped(case: str, dm: MTPPDataModule, **at_least: int) -> dict:
    """Assert the run went on (samples kept, finite arrays) and the counts are reported."""
    report = dm.report
    assert report["kept"] > 0 and report["samples_train"] > 0
    for k in ("history", "future", "lanes", "origin"):
        assert np.isfinite(np.asarray(dm.cache.arrays[k])).all(), k
    for k, n in at_least.items():
        assert report.get(k, 0) >= n, (k, report)
    on_disk = json.loads((dm.cache_folder / "report.json").read_text())
    assert all(on_disk.get(k) == report[k] for k in at_least)
    return report


# ---- helpers ---------------------------------------------------------------------------------------------
@pytest.fixture
def world(tiny_world: Path, tmp_path: Path) -> Path:
    """A private copy of the 3-scene tiny world, to break."""
    return Path(shutil.copytree(tiny_world, tmp_path / "world"))


def table(root: Path, name: str) -> list[dict]:
    return json.loads((root / VERSION / f"{name}.json").read_text())


def write(root: Path, name: str, rows: list[dict]) -> None:
    (root / VERSION / f"{name}.json").write_text(json.dumps(rows))  # NaN/inf are written as NaN/Infinity


def datamodule(source: dict, tmp_path: Path) -> MTPPDataModule:
    dm = MTPPDataModule(source=source, cache_dir=str(tmp_path / "cache"), process_workers=1, batch_size=8)
    dm.prepare_data()
    dm.setup("fit")
    return dm


def nusc(root: Path) -> dict:
    return {"_target_": "mtpp.sources.NuScenesSource", "dataroot": str(root), "version": VERSION}


def vehicle_annotations(root: Path) -> list[dict]:
    """Annotations of vehicles in the middle of their track (a prev and a next), table order."""
    cats = {c["token"]: c["name"] for c in table(root, "category")}
    vehicle = {i["token"] for i in table(root, "instance") if cats[i["category_token"]].startswith("vehicle.")}
    return [a for a in table(root, "sample_annotation") if a["instance_token"] in vehicle and a["prev"] and a["next"]]


def dump(obj: object, path: Path) -> Path:
    path.write_bytes(pickle.dumps(obj))
    return path


def fake_scenario(lanes: bool = True) -> dict:
    """A 2 s, 10 Hz ScenarioNet scenario: one car driving along a straight 2-lane road at 10 m/s."""
    T = 61  # 6 s at 10 Hz -> 13 keyframes
    pos = np.zeros((T, 3))
    pos[:, 0] = np.arange(T) * 1.0
    state = {"position": pos, "valid": np.ones(T, bool), "heading": np.zeros(T)}
    features = {
        f"L{i}": {"type": "LANE_SURFACE_STREET", "polyline": [(x0, y, 0), (x0 + 100.0, y, 0)]}
        for i, (x0, y) in enumerate([(-20.0, 0.0), (80.0, 0.0), (-20.0, 3.5), (80.0, 3.5)])
    }
    return {
        "id": "fake",
        "metadata": {"sample_rate": 0.1, "ts": np.arange(T) * 0.1, "sdc_id": "ego"},
        "tracks": {"car": {"type": "VEHICLE", "state": state}},
        "map_features": features if lanes else {},
    }


# ---- nuScenes tables: errors -----------------------------------------------------------------------------
def test_missing_table(world):
    (world / VERSION / "visibility.json").unlink()
    with pytest.raises(DataError) as e:
        NuScenesSource(world)
    error("missing table file", e, "visibility.json", "missing")


@pytest.mark.parametrize("content", ['[{"token": "a", ', '{"token": "not a list"}'], ids=["truncated", "not-a-list"])
def test_invalid_json_table(world, content):
    (world / VERSION / "sample.json").write_text(content)
    with pytest.raises(DataError) as e:
        NuScenesSource(world)
    error(f"invalid JSON table ({'truncated' if content.startswith('[') else 'dict, not list'})", e, "sample.json")


def test_dangling_instance_token(world):
    anns = table(world, "sample_annotation")
    anns[5]["instance_token"] = "deadbeef"
    write(world, "sample_annotation", anns)
    with pytest.raises(DataError) as e:
        NuScenesSource(world)
    error(
        "dangling token (sample_annotation.instance_token)",
        e,
        "sample_annotation.json",
        anns[5]["token"],
        "instance_token",
        "deadbeef",
    )


def test_dangling_log_token(world):
    scenes = table(world, "scene")
    scenes[1]["log_token"] = "deadbeef"
    write(world, "scene", scenes)
    with pytest.raises(DataError) as e:
        NuScenesSource(world)
    error("dangling token (scene.log_token)", e, "scene.json", "log_token", "deadbeef")


@pytest.mark.parametrize("name", ["sample_annotation", "instance"])
def test_duplicate_tokens(world, name):
    rows = table(world, name)
    rows.append(dict(rows[3]))
    write(world, name, rows)
    with pytest.raises(DataError) as e:
        NuScenesSource(world)
    error(f"duplicate token ({name})", e, f"{name}.json", "duplicate token", rows[3]["token"])


# ---- map expansion: errors -------------------------------------------------------------------------------
def test_missing_map_expansion(world):
    (world / "maps" / "expansion" / "boston-seaport.json").unlink()
    with pytest.raises(DataError) as e:
        list(NuScenesSource(world).scenes())
    error("missing map expansion file", e, "boston-seaport.json", "missing")


def test_wrong_map_version(world):
    f = world / "maps" / "expansion" / "singapore-onenorth.json"
    data = json.loads(f.read_text())
    data["version"] = "1.0"
    f.write_text(json.dumps(data))
    with pytest.raises(DataError) as e:
        list(NuScenesSource(world).scenes())
    error("wrong map version", e, "singapore-onenorth.json", "outdated")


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


# ---- ScenarioNet ------------------------------------------------------------------------------------------
def test_scenarionet_missing_key(tmp_path):
    bad = fake_scenario()
    del bad["metadata"]["sample_rate"]
    dump(bad, tmp_path / "sd_broken.pkl")
    with pytest.raises(DataError) as e:
        list(ScenarioNetSource(tmp_path).scenes())
    error("ScenarioNet pickle with a missing key", e, "sd_broken.pkl", "metadata.sample_rate")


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
        dump(fake_scenario(lanes=False), tmp_path / "data" / f"sd_{n}.pkl")
    with pytest.raises(DataError) as e:
        datamodule({"_target_": "mtpp.sources.scenarionet.ScenarioNetSource", "root": str(tmp_path / "data")}, tmp_path)
    error("ScenarioNet data without lanes", e, "no training samples", "report.json")


# ---- empty / missing folders -----------------------------------------------------------------------------
@pytest.mark.parametrize("kind", ["nuscenes", "scenarionet"])
def test_empty_and_missing_dataroot(tmp_path, kind):
    make = (lambda p: NuScenesSource(p)) if kind == "nuscenes" else (lambda p: ScenarioNetSource(p))
    with pytest.raises(DataError) as e:
        make(tmp_path)
    error(f"empty data folder ({kind})", e, str(tmp_path))
    with pytest.raises(DataError) as e:
        make(tmp_path / "does-not-exist")
    error(f"dataroot does not exist ({kind})", e, "does-not-exist")


# ---- through the real CLI: exit code 2, one line on stderr, no traceback --------------------------------
def cli(tmp_path: Path, *overrides: str) -> subprocess.CompletedProcess:
    """train.py without debug=tiny: (kept minimal: each CLI case costs seconds)."""
    args = [
        sys.executable,
        "train.py",
        f"paths.data_dir={tmp_path / 'data'}",
        f"hydra.run.dir={tmp_path / 'run'}",
        "logger=csv",
        "data.process_workers=1",
        *overrides,
    ]
    return subprocess.run(args, cwd=ROOT, capture_output=True, text=True, timeout=300)


def cli_error(case: str, r: subprocess.CompletedProcess, *names: str) -> None:
    assert r.returncode == 2, r.stderr[-3000:]
    assert "Traceback" not in r.stderr and "Error executing job" not in r.stderr, r.stderr[-3000:]
    lines = [ln for ln in r.stderr.splitlines() if ln.startswith("mtpp: error:")]
    assert len(lines) == 1, r.stderr[-3000:]
    for n in names:
        assert n in lines[0], (n, lines[0])


def test_cli_dataroot_does_not_exist(tmp_path):
    r = cli(tmp_path, "data=nuscenes", f"data.dataroot={tmp_path / 'nowhere'}")
    cli_error("dataroot does not exist", r, "nowhere", "does not exist")


def test_cli_dangling_token(world, tmp_path):
    anns = table(world, "sample_annotation")
    anns[0]["sample_token"] = "deadbeef"
    write(world, "sample_annotation", anns)
    r = cli(tmp_path, "data=nuscenes", f"data.dataroot={world}")
    cli_error("dangling token", r, "sample_annotation.json", "sample_token", "deadbeef")


def test_cli_map_model_without_raster(tiny_world, tmp_path):
    r = cli(tmp_path, "data=nuscenes", f"data.dataroot={tiny_world}", "model=map", "data.process.raster_size=0")
    cli_error("model=map with data.process.raster_size=0", r, "model=map", "raster_size")


@needs_scenarionet
def test_cli_lane_model_on_scenarionet_without_lanes(tmp_path):
    folder = tmp_path / "nolanes"
    folder.mkdir()
    for p in sorted(SCENARIONET.glob("*.pkl"))[:3]:
        data = pickle.loads(p.read_bytes())
        data["map_features"] = {
            k: v for k, v in data["map_features"].items() if not str(v.get("type", "")).startswith("LANE")
        }
        dump(data, folder / p.name)
    r = cli(tmp_path, "data=scenarionet", f"data.dataroot={folder}", "model=lane")
    cli_error("model=lane on ScenarioNet pickles without lanes", r, "no training samples")
