"""Fault injection, round 2 (issue 17): untrusted pickles, empty splits, stale caches, invalid headings, timeline
gaps, checkpoints, the file system, config values, group options and Predictor inputs.

Outcomes as in test_faults.py: "error", "dropped" (counted in the report), or "tolerated" (repaired or rebuilt,
with a warning and counts).
"""

from __future__ import annotations

import json
import os
import pickle
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import TINY_MODEL
from test_faults import (
    SCENARIONET,
    cli,
    cli_error,
    datamodule,
    dump,
    error,
    fake_scenario,
    needs_scenarionet,
    nusc,
    table,
    vehicle_annotations,
    write,
)

from mtpp.checkpoints import check_checkpoint, check_state_fits
from mtpp.config_checks import check_config
from mtpp.data.cache import SampleCache
from mtpp.data.datamodule import MTPPDataModule
from mtpp.data.samples import ProcessConfig, process_scene
from mtpp.domain import fill_headings, timeline_slots
from mtpp.errors import ConfigError, DataError
from mtpp.models.module import MTPPModule
from mtpp.sources import NuScenesSource
from mtpp.sources.scenarionet import ScenarioNetSource

ROOT = Path(__file__).resolve().parents[2]
TINY_MODEL = {**TINY_MODEL, "plot_every_n_epochs": 0}


@pytest.fixture
def world(tiny_world: Path, tmp_path: Path) -> Path:
    return Path(shutil.copytree(tiny_world, tmp_path / "world"))


def long_scenario() -> dict:
    """fake_scenario stretched to 20 s (41 keyframes) on a 300 m road, so that it has samples."""
    data = fake_scenario()
    T = 201
    pos = np.zeros((T, 3))
    pos[:, 0] = np.arange(T) * 1.0  # 10 m/s
    data["tracks"]["car"]["state"] = {"position": pos, "valid": np.ones(T, bool), "heading": np.zeros(T)}
    data["metadata"]["ts"] = np.arange(T) * 0.1
    data["map_features"] = {
        f"L{i}": {"type": "LANE_SURFACE_STREET", "polyline": [(x0, y, 0), (x0 + 100.0, y, 0)]}
        for i, (x0, y) in enumerate((x, y) for x in (-20.0, 80.0, 180.0, 280.0) for y in (0.0, 3.5))
    }
    return data


def scenarionet_dir(tmp_path: Path, n: int = 3) -> Path:
    folder = tmp_path / "sn"
    folder.mkdir(exist_ok=True)
    for i in range(n):
        dump(long_scenario(), folder / f"sd_{i}.pkl")
    return folder


def sn_source(folder: Path) -> dict:
    return {"_target_": "mtpp.sources.scenarionet.ScenarioNetSource", "root": str(folder)}


# ---- 1. untrusted pickles --------------------------------------------------------------------------------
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


def test_pickle_with_a_foreign_class_is_refused(tmp_path):
    from collections import Counter

    data = fake_scenario()
    data["metadata"]["extra"] = Counter(a=1)
    dump(data, tmp_path / "sd_class.pkl")
    with pytest.raises(DataError) as e:
        list(ScenarioNetSource(tmp_path).scenes())
    error("ScenarioNet pickle with a class outside the allow-list", e, "sd_class.pkl", "collections.Counter")


# ---- 2. empty splits, before training ---------------------------------------------------------------------
@needs_scenarionet
def test_real_scenes_default_split_empty_test_before_training(tmp_path):
    three = tmp_path / "three"
    three.mkdir()
    for n in ("0553", "0757", "0796"):  # the default split puts scene-0757 into test, which has no samples under
        name = f"sd_nuscenes_v1.0-mini_scene-{n}.pkl"
        (three / name).symlink_to(SCENARIONET / name)
    paper_lanes = {"on_lane": "centreline", "extension_backtrack": False, "unextendable_side": "drop"}  # these rules
    dm = MTPPDataModule(
        source=sn_source(three), process=paper_lanes, cache_dir=str(tmp_path / "cache"), process_workers=1
    )
    dm.prepare_data()
    dm.setup("fit")
    assert dm.split_sizes()["test"] == 0 and dm.split_sizes()["train"] > 0
    with pytest.raises(DataError) as e:
        dm.check_splits(test=True)
    error(
        "empty test split (real scenes 0553, 0757, 0796, default split)",
        e,
        "test split is empty",
        "have no samples",
        "data.split.ratios",
    )
    dm.check_splits(test=False)  # test=false: training may go on


def test_cli_val_ratio_zero_refused_before_training(tmp_path):
    r = cli(tmp_path, "debug=tiny", "data.split.ratios=[1,0,0]")
    cli_error("data.split.ratios=[1,0,0] (empty val split)", r, "val split is empty", "gives it no share")
    assert not (tmp_path / "run" / "checkpoints").exists()  # nothing was trained


@pytest.mark.slow
def test_cli_test_ratio_zero_skips_testing(tmp_path):
    r = cli(tmp_path, "debug=tiny", "data.split.ratios=[0.9,0.1,0]", "baseline_rows=[]")
    assert r.returncode == 0, r.stderr[-3000:]
    assert "testing is skipped" in r.stdout + r.stderr
    m = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert not any(k.startswith("test/") for k in m) and m["data/samples_test"] == 0 and m["data/samples_train"] > 0


# ---- 3. the cache follows the input files -----------------------------------------------------------------
def test_cache_rebuilt_when_inputs_change(tmp_path, caplog):
    folder = scenarionet_dir(tmp_path, n=4)
    dm = datamodule(sn_source(folder), tmp_path)
    assert dm.report["scenes"] == 4
    before = dm.report["kept"]
    (folder / "sd_3.pkl").unlink()
    dm = datamodule(sn_source(folder), tmp_path)
    assert dm.report["scenes"] == 3 and dm.report["kept"] == before * 3 // 4
    assert "input files changed" in caplog.text and "1 deleted (e.g. sd_3.pkl)" in caplog.text
    (folder / "sd_2.pkl").write_bytes(b"")  # emptied
    with pytest.raises(DataError) as e:
        datamodule(sn_source(folder), tmp_path)
    error("cache built from pickles that were then emptied", e, "sd_2.pkl", "cannot unpickle")


def test_unchanged_inputs_reuse_the_cache(world, tmp_path):
    dm = datamodule(nusc(world), tmp_path)
    stamp = (dm.cache_folder / "meta.json").stat().st_mtime_ns
    assert json.loads((dm.cache_folder / "meta.json").read_text())["inputs"]  # the fingerprint is stored
    dm2 = datamodule(nusc(world), tmp_path)
    assert (dm2.cache_folder / "meta.json").stat().st_mtime_ns == stamp  # not rebuilt


def test_truncated_array_in_complete_cache(world, tmp_path, caplog):
    dm = datamodule(nusc(world), tmp_path)
    f = dm.cache_folder / "future.npy"
    f.write_bytes(f.read_bytes()[:200])
    with pytest.raises(DataError) as e:
        SampleCache(dm.cache_folder)
    error("truncated array in a complete cache (read directly)", e, "future.npy", "truncated or corrupt")
    dm2 = datamodule(nusc(world), tmp_path)
    assert "rebuilding the cache" in caplog.text and len(dm2.cache) == len(dm.cache)


# ---- file system -----------------------------------------------------------------------------------------
def test_cache_dir_not_writable(world, tmp_path):
    blocker = tmp_path / "a-file"
    blocker.write_text("x")
    with pytest.raises(DataError) as e:
        MTPPDataModule(source=nusc(world), cache_dir=str(blocker / "cache"), process_workers=1).prepare_data()
    error("cache dir not writable (a file in the way)", e, "a-file", "cannot write the cache")


def test_disk_full_leaves_no_temporary(world, tmp_path, monkeypatch):
    import errno

    import mtpp.data.cache as cache

    def full(path, *a, **k):
        raise OSError(errno.ENOSPC, "No space left on device", str(path))

    monkeypatch.setattr(cache.np, "save", full)
    with pytest.raises(DataError) as e:
        MTPPDataModule(source=nusc(world), cache_dir=str(tmp_path / "cache"), process_workers=1).prepare_data()
    assert not list((tmp_path / "cache").glob(".tmp-*"))
    error("disk full while writing the cache", e, "No space left on device", ".npy")


def test_error_mid_build_leaves_no_temporary(tmp_path):
    folder = scenarionet_dir(tmp_path, n=2)
    bad = fake_scenario()
    del bad["metadata"]["sample_rate"]
    dump(bad, folder / "sd_9.pkl")
    with pytest.raises(DataError):
        datamodule(sn_source(folder), tmp_path)
    assert not list((tmp_path / "cache").glob(".tmp-*"))


def test_stale_temporaries_of_dead_processes_are_removed(world, tmp_path, tiny_world):
    from mtpp.world import ensure_world

    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    pid = int(dead.stdout)  # a process that has exited
    cache_tmp = tmp_path / "cache" / f".tmp-0123456789abcdef-{pid}"
    cache_tmp.mkdir(parents=True)
    world_tmp = tmp_path / "worlds" / f".world-0123456789.tmp-{pid}"
    world_tmp.mkdir(parents=True)
    alive_tmp = tmp_path / "worlds" / f".world-0123456789.tmp-{os.getpid()}"
    datamodule(nusc(world), tmp_path)
    ensure_world(tmp_path / "worlds", scenes=1, keyframes=20, grid=(4, 3))
    assert not cache_tmp.exists() and not world_tmp.exists() and not alive_tmp.exists()


# ---- 4. invalid headings ---------------------------------------------------------------------------------
def turns_and_report(root: Path, tmp_path: Path, name: str) -> tuple[int, dict]:
    dm = MTPPDataModule(source=nusc(root), cache_dir=str(tmp_path / name), process_workers=1)
    dm.prepare_data()
    dm.setup("fit")
    return int(np.asarray(dm.cache.arrays["turn"]).sum()), dm.report


def repaired_agree(clean, broken) -> tuple[int, int]:
    """(samples whose repaired headings now and at the end of the future are both known, of them the ones whose
    turn label equals the clean data's), matching samples by (instance, keyframe)."""
    a, ia, _ = process_scene(clean, ProcessConfig())
    b, ib, _ = process_scene(broken, ProcessConfig())
    turn = {(ia[i], int(k)): bool(t) for i, k, t in zip(a["instance"], a["keyframe"], a["turn"])}
    known = same = 0
    for i, k, t in zip(b["instance"], b["keyframe"], b["turn"]):
        h = broken.tracks[ib[i]].heading
        if (ib[i], int(k)) in turn and np.isfinite(h[k]) and np.isfinite(h[k + 12]):
            known += 1
            same += turn[(ib[i], int(k))] == bool(t)
    return known, same


@pytest.mark.parametrize("kind", ["nan", "zero"])
def test_invalid_quaternions_counted_and_repaired(world, tiny_world, tmp_path, kind):
    anns = table(world, "sample_annotation")
    vehicles = {a["token"] for a in vehicle_annotations(world)}
    n = 0
    for a in anns:
        if a["token"] in vehicles:
            a["rotation"] = [float("nan")] * 4 if kind == "nan" else [0.0] * 4
            n += 1
    write(world, "sample_annotation", anns)
    clean_turns, clean = turns_and_report(tiny_world, tmp_path, "clean")
    turns, rep = turns_and_report(world, tmp_path, "broken")
    assert rep["headings_invalid"] == n == rep["headings_from_displacement"] + rep["headings_unknown"]
    # ~1 in 5 vehicle boxes moves (calibrated world); standing ones stay unknown
    assert rep["headings_from_displacement"] > 0.15 * n
    known = same = 0
    for c, b in zip(NuScenesSource(tiny_world).scenes(), NuScenesSource(world).scenes()):
        k, s = repaired_agree(c, b)
        known, same = known + k, same + s
    assert known > 0 and same >= 0.9 * known, (same, known)  # the repaired headings give the clean turn labels
    assert turns <= 1.3 * clean_turns, (turns, clean_turns)  # stopped cars without a heading are no "turns"


@needs_scenarionet
def test_scenarionet_all_nan_headings(tmp_path):
    src = sorted(SCENARIONET.glob("*.pkl"))[0]
    data = pickle.loads(src.read_bytes())
    for rec in data["tracks"].values():
        rec["state"]["heading"] = np.full_like(np.asarray(rec["state"]["heading"], float), np.nan)
    dump(data, tmp_path / src.name)
    clean = ScenarioNetSource(SCENARIONET).load(src)
    broken = ScenarioNetSource(tmp_path).load(tmp_path / src.name)
    assert broken.counts["headings_invalid"] == sum(int(t.valid.sum()) for t in broken.tracks.values())
    a, _, ca = process_scene(clean, ProcessConfig())
    b, _, cb = process_scene(broken, ProcessConfig())
    known, same = repaired_agree(clean, broken)
    assert known > 0 and same >= 0.9 * known, (same, known)
    assert b["turn"].sum() <= 1.3 * a["turn"].sum(), (int(b["turn"].sum()), int(a["turn"].sum()))


def test_heading_fallback_is_causal():
    xy = np.stack([np.arange(10.0), np.zeros(10)], 1)
    valid = np.ones(10, bool)
    bad = np.zeros(10, bool)
    bad[[0, 5]] = True
    h = np.zeros(10)
    assert fill_headings(xy, valid, h, bad) == (1, 1)  # step 0 has no past: unknown
    assert np.isnan(h[0]) and h[5] == 0.0
    xy2 = xy.copy()
    xy2[6:, 1] = 50.0  # the future turns north: the fallback at 5 must not see it
    h2 = np.zeros(10)
    fill_headings(xy2, valid, h2, bad)
    assert h2[5] == h[5]


# ---- 5. timelines --------------------------------------------------------------------------------------
def test_timeline_slots_rules():
    kept, slot, c = timeline_slots(np.arange(10) * 0.5, 0.5)
    assert kept.all() and (slot == np.arange(10)).all() and not c
    ts = np.r_[np.arange(5), np.arange(8, 12), 200, 200.5] * 0.5  # 3 missing, then a 94 s jump of 2 keyframes
    kept, slot, c = timeline_slots(np.r_[ts[:3], ts[2] + 0.1, ts[3:]], 0.5)
    assert c == {
        "timeline_gaps": 1,
        "keyframes_missing": 3,
        "keyframes_off_rate": 1,
        "timeline_cuts": 1,
        "keyframes_dropped_at_cut": 2,
    }
    assert slot[kept].tolist() == [0, 1, 2, 3, 4, 8, 9, 10, 11]


def shift_after(root: Path, scene_index: int, k: int, seconds: float) -> str:
    scene = table(root, "scene")[scene_index]
    samples = table(root, "sample")
    mine = sorted((s for s in samples if s["scene_token"] == scene["token"]), key=lambda s: s["timestamp"])
    later = {s["token"] for s in mine[k:]}
    for s in samples:
        if s["token"] in later:
            s["timestamp"] += int(seconds * 1e6)
    write(root, "sample", samples)
    return scene["name"]


def test_missing_keyframes_detected(world, tiny_world, tmp_path):
    name = shift_after(world, 0, 20, 1.5)  # as if 3 keyframes were removed after the 20th
    (clean,) = NuScenesSource(tiny_world, scenes=[name]).scenes()
    (gap,) = NuScenesSource(world, scenes=[name]).scenes()
    assert gap.counts == {"timeline_gaps": 1, "keyframes_missing": 3}
    assert gap.num_steps == clean.num_steps + 3 and np.allclose(np.diff(gap.timestamps), 0.5)
    _, _, c_clean = process_scene(clean, ProcessConfig())
    _, _, c_gap = process_scene(gap, ProcessConfig())
    assert c_gap["candidates"] < c_clean["candidates"]  # no window spans the 2 s jump
    dm = datamodule(nusc(world), tmp_path)
    assert dm.report["timeline_gaps"] == 1 and dm.report["keyframes_missing"] == 3


def test_sample_moved_to_another_scene(world, tiny_world, tmp_path):
    scenes = table(world, "scene")
    samples = table(world, "sample")
    victim = next(s for s in samples if s["scene_token"] == scenes[1]["token"])
    victim["scene_token"] = scenes[0]["token"]  # spliced into scene 0's timeline
    write(world, "sample", samples)
    (clean,) = NuScenesSource(tiny_world, scenes=[scenes[0]["name"]]).scenes()
    (spliced,) = NuScenesSource(world, scenes=[scenes[0]["name"]]).scenes()
    assert spliced.counts == {"timeline_cuts": 1, "keyframes_dropped_at_cut": 1}
    assert spliced.num_steps == clean.num_steps and spliced.tracks.keys() == clean.tracks.keys()
    dm = datamodule(nusc(world), tmp_path)
    assert dm.report["timeline_cuts"] == 1


def test_empty_arcline_list_counted(world, tmp_path):
    f = world / "maps" / "expansion" / "boston-seaport.json"
    data = json.loads(f.read_text())
    for token in list(data["arcline_path_3"])[:10]:
        data["arcline_path_3"][token] = []
    f.write_text(json.dumps(data))
    dm = datamodule(nusc(world), tmp_path)
    assert dm.report["lanes_unusable"] >= 1


def test_scenarionet_ts_gap(tmp_path):
    data = fake_scenario()
    data["metadata"]["ts"] = np.r_[np.arange(30), np.arange(40, 71)] * 0.1  # 1 s of frames missing
    dump(data, tmp_path / "sd_gap.pkl")
    (s,) = ScenarioNetSource(tmp_path).scenes()
    assert s.counts == {"timeline_gaps": 1, "keyframes_missing": 10}
    assert s.num_steps == 15 and np.allclose(np.diff(s.timestamps), 0.5)
    assert (~s.tracks["car"].valid).sum() == 2  # the 2 keyframes in the gap


# ---- checkpoints -------------------------------------------------------------------------------------------
@pytest.fixture
def ckpt(tmp_path) -> Path:
    import lightning as L

    model = MTPPModule(**TINY_MODEL)
    path = tmp_path / "model.ckpt"
    torch.save(
        {
            "state_dict": model.state_dict(),
            "hyper_parameters": dict(model.hparams),
            "pytorch-lightning_version": L.__version__,
        },
        path,
    )
    return path


def test_checkpoint_faults(ckpt, tmp_path):
    from mtpp.eval import load_module

    dm = MTPPDataModule(source={}, process={})
    assert isinstance(load_module(str(ckpt), dm), MTPPModule)  # the good one loads
    cut = tmp_path / "cut.ckpt"
    cut.write_bytes(ckpt.read_bytes()[:1000])
    junk = tmp_path / "junk.ckpt"
    junk.write_text("not a checkpoint")
    cases = {
        "truncated checkpoint": (cut, "cut.ckpt"),
        "not a checkpoint": (junk, "junk.ckpt"),
        "checkpoint path is a folder": (tmp_path, "is a folder"),
        "checkpoint does not exist": (tmp_path / "nope.ckpt", "no such checkpoint"),
    }
    for case, (path, name) in cases.items():
        with pytest.raises((DataError, ConfigError)) as e:
            load_module(str(path), dm)
        error(case, e, name)
    with pytest.raises(ConfigError) as e:
        check_state_fits(check_checkpoint(ckpt), ckpt, MTPPModule(**{**TINY_MODEL, "d_model": 32, "heads": 4}))
    error("checkpoint whose shapes disagree with the config", e, "model.ckpt", "differ in shape", "d_model")


def test_cli_eval_truncated_checkpoint(ckpt, tmp_path, tiny_world):
    cut = tmp_path / "cut.ckpt"
    cut.write_bytes(ckpt.read_bytes()[:1000])
    r = subprocess.run(
        [
            sys.executable,
            "eval.py",
            "data=nuscenes",
            f"data.dataroot={tiny_world}",
            f"paths.data_dir={tmp_path / 'data'}",
            f"hydra.run.dir={tmp_path / 'run'}",
            "data.process_workers=1",
            f"ckpt_path={cut}",
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
    )
    cli_error("eval.py with a truncated checkpoint", r, "cut.ckpt", "not a readable checkpoint")


# ---- config values at composition time ---------------------------------------------------------------------
@pytest.mark.parametrize(
    "override,names",
    [
        ("data.batch_size=-1", ["data.batch_size", ">= 1"]),
        ("data.turn_upsampling=0", ["data.turn_upsampling", ">= 1"]),
        ("data.process.spacing=0", ["data.process.spacing", "> 0"]),
        ("model.heads=3", ["model.heads=3", "model.d_model=32"]),
        ("model.alpha=1.5", ["model.alpha", "[0, 1]"]),
        ("world.scenes=0", ["world.scenes", "[1, 624]"]),
        ("+world.foo=1", ["world.foo", "unknown"]),
        ("trainer.max_epochs=0", ["trainer.max_epochs=0", "untrained"]),
        ("data.split.ratios=[0.5,0.5]", ["data.split.ratios", "three"]),
        ("data.process.smoothing=yes", ["data.process.smoothing", "filter"]),
        ("model.offset_bands=8", ["model.offset_bands=8", "a list of speeds"]),
        ("model.offset_bands=null", ["model.offset_bands=None", "a list of speeds"]),
    ],
)
def test_config_values_checked(tmp_path, override, names, tiny_config):
    cfg = tiny_config(tmp_path / "data", tmp_path, override)
    with pytest.raises(ConfigError) as e:
        check_config(cfg, "train")
    error(f"config value {override}", e, *names)


def test_default_configs_pass(tmp_path, tiny_config):
    for extra in ([], ["experiment=quick"], ["model=map"], ["model=none", "decoding=nar"]):
        check_config(tiny_config(tmp_path / "data", tmp_path, *extra), "train")


def test_cli_config_value_and_unknown_group(tmp_path):
    r = cli(tmp_path, "data.batch_size=-1")
    cli_error("data.batch_size=-1", r, "data.batch_size=-1", ">= 1")
    r = cli(tmp_path, "model=foo")
    cli_error("unknown group option model=foo", r, "model=foo", "lane, map, none")


def test_mtpp_world_arguments(tmp_path):
    for args, name in ((["--scenes", "0"], "--scenes"), (["--missing-connectors", "2"], "--missing-connectors")):
        r = subprocess.run(
            [sys.executable, "-m", "mtpp.world.cli", "--out", str(tmp_path / "w"), *args],
            cwd=ROOT,
            capture_output=True,
            text=True,
            timeout=120,
        )
        cli_error(f"mtpp-world {' '.join(args)}", r, name)
    assert not (tmp_path / "w").exists()


# ---- Predictor inputs ------------------------------------------------------------------------------------
def test_predictor_wrong_shapes():
    from mtpp.predictor import Predictor

    pred = Predictor(MTPPModule(**TINY_MODEL).eval())
    lane = {"L": np.stack([np.arange(0, 200.0, 1.0), np.zeros(200)], 1)}
    good = np.stack([np.arange(10.0), np.zeros(10)], 1)
    assert pred.predict({"a": good}, lane)["a"].paths is not None
    for case, xy, name in (
        ("xyz instead of xy", np.c_[good, np.zeros(10)], "xy[:, :2]"),
        ("transposed", good.T, "xy.T"),
        ("flat", good.ravel(), "(20,)"),
    ):
        with pytest.raises(DataError) as e:
            pred.predict({"a": xy}, lane)
        error(f"Predictor history {case}", e, "histories['a']", "(N, 2)", name)
