"""Fault injection through the real CLIs (tests/faults.py): a broken input or config value ends in exit code 2 with
one `mtpp: error:` line on stderr and no traceback, before anything is trained."""

from __future__ import annotations

import json
import pickle
import subprocess
import sys
from pathlib import Path

import pytest
from faults import SCENARIONET, cli_error, dump, needs_scenarionet, table, write

ROOT = Path(__file__).resolve().parents[2]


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


def test_cli_misspelt_key_is_one_line_with_the_closest_key(tmp_path):
    """Hydra's own message for a key the config lacks is several lines and exit code 1."""
    r = cli(tmp_path, "data=nuscenes", "data.datarot=/data/sets/nuscenes")
    cli_error("misspelt key data.datarot", r, "data.datarot", "no such key", "did you mean data.dataroot?")
    r = cli(tmp_path, "zzqx=3")
    cli_error("unknown key zzqx", r, "zzqx", "no such key", "+zzqx=")


def test_cli_challenge_split_with_ratios(tmp_path):
    """data.split.kind=challenge uses the official scene lists: ratios would be silently ignored."""
    r = cli(tmp_path, "debug=tiny", "data.split.kind=challenge", "data.split.ratios=[0.5,0.25,0.25]")
    cli_error("data.split.kind=challenge with ratios", r, "data.split.ratios=[0.5, 0.25, 0.25]", "kind=challenge")


def test_mtpp_world_over_an_existing_world(tmp_path):
    out = tmp_path / "w"
    (out / "v1.0-trainval").mkdir(parents=True)
    (out / "v1.0-trainval" / "scene.json").write_text("[]")
    args = [sys.executable, "-m", "mtpp.world.cli", "--out", str(out), "--scenes", "1"]
    r = subprocess.run(args, cwd=ROOT, capture_output=True, text=True, timeout=120)
    cli_error("mtpp-world --out over a world", r, str(out), "already holds a world", "--force")
    assert (out / "v1.0-trainval" / "scene.json").read_text() == "[]"  # untouched
    r = subprocess.run([*args, "--force"], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-3000:]
    assert len(json.loads((out / "v1.0-trainval" / "scene.json").read_text())) == 1
