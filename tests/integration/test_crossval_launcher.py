"""mtpp.crossval's folds as Hydra multirun jobs: the joblib launcher (folds in parallel processes) gives exactly the
basic launcher's (one after the other) folds, each in <out>/<method>/<scene>/, with the held-out validation of
Trajectron++'s folds (--val fewest)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from faults import scenarionet_dir

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def three_scenes(tmp_path_factory) -> Path:
    return scenarionet_dir(tmp_path_factory.mktemp("three-scenes"), 3, name="scene")


def crossval(scenes: Path, out: Path, *args: str) -> dict:
    argv = [sys.executable, "-m", "mtpp.crossval", "--dataroot", str(scenes), "--out", str(out), "--methods", "paper"]
    argv += ["--val", "fewest", *args, "--extra", "debug=tiny", "logger=csv", f"paths.data_dir={out.parent / 'data'}"]
    r = subprocess.run(argv, cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-3000:]
    assert r.stdout.count("+ python train.py --multirun") == 1
    return json.loads((out / "crossval.json").read_text())


def test_joblib_folds_equal_basic_folds(three_scenes, tmp_path):
    basic = crossval(three_scenes, tmp_path / "basic")
    joblib = crossval(three_scenes, tmp_path / "joblib", "--launcher", "joblib")
    assert joblib["launcher"] == "joblib" and basic["launcher"] == "basic"
    assert joblib["methods"] == basic["methods"]  # the same pooled numbers, to the last digit
    assert basic["folds"]["paper"] == ["scene-0", "scene-1", "scene-2"]
    assert basic["fold_scenes"]["scene-0"] == {"train": ["scene-2"], "val": ["scene-1"], "test": ["scene-0"]}
    for scene in basic["fold_scenes"]:
        metrics = json.loads((tmp_path / "joblib" / "paper" / scene / "metrics.json").read_text())
        assert metrics["data/samples_test"] == 25 and metrics["data/samples_val"] == 25  # its own val scene
        config = (tmp_path / "joblib" / "paper" / scene / ".hydra" / "config.yaml").read_text()
        assert f"- {scene}" in config and "val: fewest" in config
    assert basic["methods"]["paper"]["MTPP"]["samples"] == 75
