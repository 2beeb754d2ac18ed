"""Fault injection (tests/faults.py) for the DataModule: its cache follows the input files (rebuilt when they change
or an array is truncated, reused when unchanged), a file system that fails ends in one line and leaves no temporary,
and a split left empty is refused before training."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest
from faults import (
    SCENARIONET,
    datamodule,
    dump,
    error,
    fake_scenario,
    needs_scenarionet,
    nusc,
    scenarionet_dir,
    sn_source,
)

from mtpp.data.cache import SampleCache
from mtpp.data.datamodule import MTPPDataModule
from mtpp.errors import DataError


# ---- empty splits, before training ---------------------------------------------------------------------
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


# ---- the cache follows the input files -----------------------------------------------------------------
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


@pytest.mark.parametrize("where", ["np.save", "rows"])  # drivable.npy; the arrays streamed scene by scene
def test_disk_full_leaves_no_temporary(world, tmp_path, monkeypatch, where):
    import errno

    import mtpp.data.cache as cache

    def full(path, *a, **k):
        raise OSError(errno.ENOSPC, "No space left on device", str(path))

    if where == "np.save":
        monkeypatch.setattr(cache.np, "save", full)
    else:
        monkeypatch.setattr(cache._RowStream, "append", lambda self, a: full(self.path))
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
