"""Fault injection helpers (not a test module): break ONE thing of a valid input per case and check the one
allowed outcome, in the test files of the code under test.

Every case ends either in
  "error":   a one-line DataError/ConfigError naming the file, record or key (and, through the real CLI,
             exit code 2 with that line on stderr and no traceback), or
  "dropped": a per-record fault whose record is dropped/ignored, counted in the processing report, while
             the run goes on without NaN in the cached arrays,
or, for a few, "tolerated": repaired or rebuilt, with a warning and counts.
The `world` fixture (a private copy of the tiny world, to break) is in tests/conftest.py.
"""

from __future__ import annotations

import json
import pickle
import subprocess
from pathlib import Path

import numpy as np
import pytest

from mtpp.data.datamodule import MTPPDataModule
from mtpp.errors import ConfigError, DataError

ROOT = Path(__file__).resolve().parents[1]
VERSION = "v1.0-trainval"
SCENARIONET = ROOT.parent / "shared" / "data" / "nuscenes-mini-scenarionet"
needs_scenarionet = pytest.mark.skipif(
    not SCENARIONET.is_dir(), reason=f"shared ScenarioNet scenes not at {SCENARIONET}"
)


def error(case: str, exc: pytest.ExceptionInfo, *names: str) -> None:
    """Assert a one-line mtpp error naming every string in `names` (`case` names the fault in the messages)."""
    msg = str(exc.value)
    assert isinstance(exc.value, (DataError, ConfigError)), (case, type(exc.value))
    assert "\n" not in msg, (case, msg)
    for n in names:
        assert n in msg, f"{case}: {n!r} not in {msg!r}"


def dropped(case: str, dm: MTPPDataModule, **at_least: int) -> dict:
    """Assert the run went on (samples kept, finite arrays) and the counts are reported."""
    report = dm.report
    assert report["kept"] > 0 and report["samples_train"] > 0, (case, report)
    for k in ("history", "future", "lanes", "origin"):
        assert np.isfinite(np.asarray(dm.cache.arrays[k])).all(), (case, k)
    for k, n in at_least.items():
        assert report.get(k, 0) >= n, (case, k, report)
    on_disk = json.loads((dm.cache_folder / "report.json").read_text())
    assert all(on_disk.get(k) == report[k] for k in at_least), case
    return report


def cli_error(case: str, r: subprocess.CompletedProcess, *names: str) -> None:
    """Assert exit code 2 with exactly one `mtpp: error:` line naming every string in `names`, no traceback."""
    assert r.returncode == 2, (case, r.stderr[-3000:])
    assert "Traceback" not in r.stderr and "Error executing job" not in r.stderr, (case, r.stderr[-3000:])
    lines = [ln for ln in r.stderr.splitlines() if ln.startswith("mtpp: error:")]
    assert len(lines) == 1, (case, r.stderr[-3000:])
    for n in names:
        assert n in lines[0], (case, n, lines[0])


# ---- breaking a nuScenes-format world --------------------------------------------------------------------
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


# ---- ScenarioNet pickles -----------------------------------------------------------------------------------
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


def scenarionet_dir(tmp_path: Path, n: int = 3, name: str = "fake") -> Path:
    """A ScenarioNet folder `<tmp_path>/sn` of `n` long_scenario scenes, `<name>-0` .. (one car on a straight road
    each: n leave-one-scene-out folds)."""
    folder = tmp_path / "sn"
    folder.mkdir(exist_ok=True)
    for i in range(n):
        dump({**long_scenario(), "id": f"{name}-{i}"}, folder / f"sd_{i}.pkl")  # one scene id per file
    return folder


def sn_source(folder: Path) -> dict:
    return {"_target_": "mtpp.sources.scenarionet.ScenarioNetSource", "root": str(folder)}
