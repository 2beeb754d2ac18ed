"""mtpp.domain's timeline and heading rules (`timeline_slots`, `fill_headings`) on hand-built inputs with known
answers, and through both sources on broken inputs (fault injection, tests/faults.py): gaps and cuts in a timeline
and invalid headings are repaired or dropped, and counted."""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np
import pytest
from faults import (
    SCENARIONET,
    datamodule,
    dump,
    fake_scenario,
    needs_scenarionet,
    nusc,
    table,
    vehicle_annotations,
    write,
)

from mtpp.data.datamodule import MTPPDataModule
from mtpp.data.samples import ProcessConfig, process_scene
from mtpp.domain import fill_headings, timeline_slots
from mtpp.sources import NuScenesSource
from mtpp.sources.scenarionet import ScenarioNetSource


# ---- invalid headings ------------------------------------------------------------------------------------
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


# ---- timelines --------------------------------------------------------------------------------------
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


def test_scenarionet_ts_gap(tmp_path):
    data = fake_scenario()
    data["metadata"]["ts"] = np.r_[np.arange(30), np.arange(40, 71)] * 0.1  # 1 s of frames missing
    dump(data, tmp_path / "sd_gap.pkl")
    (s,) = ScenarioNetSource(tmp_path).scenes()
    assert s.counts == {"timeline_gaps": 1, "keyframes_missing": 10}
    assert s.num_steps == 15 and np.allclose(np.diff(s.timestamps), 0.5)
    assert (~s.tracks["car"].valid).sum() == 2  # the 2 keyframes in the gap
