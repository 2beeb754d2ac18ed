"""The one leave-one-scene-out fold definition (mtpp.data.split), shared by MTPP's crossval and Trajectron++'s, and
the crossval's Hydra multirun over the folds: hand-made scene counts with known folds."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from hydra._internal.core_plugins.basic_sweeper import BasicSweeper
from hydra.core.override_parser.overrides_parser import OverridesParser

from mtpp.baselines.trajectron.shared_samples import SplitSamples
from mtpp.baselines.trajectron.shared_samples import leave_one_scene_out as trajectron_folds
from mtpp.crossval import fold_command, sweep_command
from mtpp.data.split import fold_validation, leave_one_scene_out, make_split
from mtpp.errors import ConfigError, DataError
from mtpp.rundir import holder, waiting_lock

COUNTS = {"a": 30, "b": 10, "c": 0, "d": 10, "e": 50}  # c has no samples: it trains every fold, tests none


def test_folds_validate_on_the_training_scenes():
    folds = leave_one_scene_out(COUNTS, "train")
    assert [f["test"] for f in folds] == [["a"], ["b"], ["d"], ["e"]]
    assert folds[0] == {"train": ["b", "c", "d", "e"], "val": ["b", "c", "d", "e"], "test": ["a"]}


def test_fewest_holds_out_the_smallest_other_scene_ties_by_name():
    folds = {f["test"][0]: f for f in leave_one_scene_out(COUNTS, "fewest")}
    assert folds["a"] == {"train": ["c", "d", "e"], "val": ["b"], "test": ["a"]}  # b and d tie at 10: b
    assert folds["b"]["val"] == ["d"] and folds["b"]["train"] == ["a", "c", "e"]
    assert folds["e"]["val"] == ["b"]
    for f in folds.values():  # a fold never sees its test scene; every scene is in exactly one split
        assert sorted(f["train"] + f["val"] + f["test"]) == sorted(COUNTS)
    assert fold_validation(["a"], COUNTS, "train") == "train"


def test_datamodule_split_is_the_fold():
    """data.split.val=fewest with data.split.test=[S] is the fold of S: what a crossval job trains on."""
    for fold in leave_one_scene_out(COUNTS, "fewest"):
        got = make_split("scenes", list(COUNTS), test=fold["test"], val="fewest", counts=COUNTS)
        assert got == fold


def test_too_few_scenes_and_unknown_validation_are_one_line():
    with pytest.raises(ConfigError, match="needs >= 3 scenes with samples"):
        leave_one_scene_out({"a": 5, "b": 5, "c": 0}, "fewest")
    with pytest.raises(ConfigError, match="needs >= 2 scenes with samples"):
        leave_one_scene_out({"a": 5, "b": 0}, "train")
    with pytest.raises(ConfigError, match=r"data.split.val='middle': must be a list of scene names or one of train"):
        make_split("scenes", ["a", "b"], test=["a"], val="middle")


def test_trajectron_folds_are_mtpps_with_a_held_out_validation():
    keys = [(s, f"i{j}", 1) for s, n in COUNTS.items() for j in range(n)]
    samples = SplitSamples(keys, np.zeros((len(keys), 12, 2)))
    mtpp = leave_one_scene_out({s: n for s, n in COUNTS.items() if n}, "fewest")
    assert trajectron_folds(samples) == [(f["test"][0], f["val"][0], f["train"]) for f in mtpp]
    two = SplitSamples(keys[:40], np.zeros((40, 12, 2)))  # a and b only
    with pytest.raises(DataError, match="needs >= 3 scenes"):
        trajectron_folds(two)


def _jobs(argv: list[str]) -> list[list[str]]:
    """The overrides of each job Hydra's basic sweeper makes of a multirun command line (argv after `-m`)."""
    parsed = OverridesParser.create().parse_overrides(argv)
    return [list(job) for batch in BasicSweeper.split_arguments(parsed, None) for job in batch]


def test_the_sweep_makes_one_job_per_fold_each_its_fold_command(tmp_path):
    scenes = ["scene-0061", "odd scene,1"]
    sweep = sweep_command("paper", "REAL", scenes, tmp_path, ["seed=1"], "fewest", "joblib")
    assert sweep[:3] == ["python", "train.py", "--multirun"] and "hydra/launcher=joblib" in sweep
    assert f"hydra.sweep.dir={tmp_path / 'paper'}" in sweep and "hydra.sweep.subdir=${data.split.test.0}" in sweep
    jobs = _jobs(sweep[3:])
    assert len(jobs) == 2
    for scene, job in zip(scenes, jobs):
        single = fold_command("paper", "REAL", scene, tmp_path / "paper" / scene, ["seed=1"], "fewest")
        wanted = OverridesParser.create().parse_overrides(single[2:])
        want = {o.key_or_group: o.value() for o in wanted if not o.key_or_group.startswith("hydra")}
        got = {o.key_or_group: o.value() for o in OverridesParser.create().parse_overrides(job)}
        assert {k: v for k, v in got.items() if not k.startswith("hydra")} == want
        assert got["data.split.test"] == [scene]
    assert "hydra/launcher" not in " ".join(sweep_command("paper", "REAL", scenes, tmp_path, [], "train", "basic"))


def test_waiting_lock_takes_turns(tmp_path):
    """A second process waits for the first's pre-training turn to end, then gets it."""
    code = (
        "import sys, time; from pathlib import Path; from mtpp.rundir import waiting_lock\n"
        "with waiting_lock(Path(sys.argv[1])):\n    print('in', flush=True); time.sleep(float(sys.argv[2]))\n"
    )
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[2] / "src")}
    first = subprocess.Popen([sys.executable, "-c", code, str(tmp_path), "3"], stdout=subprocess.PIPE, env=env)
    assert first.stdout.readline().strip() == b"in"
    assert holder(tmp_path) == first.pid
    started = time.monotonic()
    with waiting_lock(tmp_path):  # blocks until the first process leaves its block
        waited = time.monotonic() - started
        assert first.poll() is not None or waited > 0.5
        assert holder(tmp_path) is None or holder(tmp_path) == os.getpid()
    first.wait()
    assert waited > 0.5 and first.returncode == 0
