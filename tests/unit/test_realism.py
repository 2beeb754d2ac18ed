"""The realism report: statistics with known answers on hand-built scenes, the world's knobs move them the
right way, and the command prints and checks the table (the calibrated default world is a slow test)."""

from __future__ import annotations

import json
import math
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from mtpp.domain import LaneGraph, Scene, Track
from mtpp.report import realism
from mtpp.sources.nusc import NuScenesSource
from mtpp.world import generate_world

REAL = Path(__file__).resolve().parents[3] / "shared" / "data" / "nuscenes-mini-scenarionet"
T = 20  # keyframes of the hand-built scene: 20 - 16 = 4 windows per full track


def _scene(tracks: dict[str, Track]) -> Scene:
    lane = np.stack([np.linspace(-100, 400, 501), np.zeros(501)], axis=1)  # along +x, y = 0
    return Scene("s", "m", 0.5, np.arange(T) * 0.5, tracks, LaneGraph({"lane": lane}))


def _track(xy: np.ndarray, heading: np.ndarray | float = 0.0) -> Track:
    heading = np.broadcast_to(np.asarray(heading, float), (len(xy),)).copy()
    return Track(np.asarray(xy, float), np.ones(len(xy), bool), heading, "vehicle.car")


def test_statistics_have_known_values():
    k = np.arange(T)
    jitter = np.zeros((T, 2))
    jitter[::2, 0] = 0.01  # alternate 0.01 / 0: every second difference is 0.02 m
    turn_heading = np.where(k < 8, 0.0, np.pi / 2)
    tracks = {
        "parked": _track(np.tile([5.0, 8.0], (T, 1))),  # fixed box, off the lane
        "jitter": _track(np.array([20.0, 9.0]) + jitter),
        "cruise": _track(np.stack([10.0 * 0.5 * k, np.full(T, 0.5)], axis=1)),  # 10 m/s, 0.5 m left of the lane
        "turner": _track(np.stack([6.0 * 0.5 * k, np.zeros(T)], axis=1), turn_heading),  # 6 m/s, heading turns 90°
        "ego": Track(np.zeros((T, 2)), np.ones(T, bool), np.zeros(T), "vehicle.ego"),  # never counted
    }
    st = realism.statistics([_scene(tracks)])
    assert st["windows"] == 4 * 4 and st["vehicles_per_scene"] == 4
    assert st["stationary_share"] == 0.5 and st["moving_share"] == 0.5
    assert st["noise_p50"] == pytest.approx(0.01, abs=1e-9)  # half the stationary windows are exact, half 0.02
    assert st["speed_p50"] == pytest.approx(8.0) and st["speed_p90"] == pytest.approx(10.0)  # 4 x 6, 4 x 10 m/s
    # the turner's window starting at k turns iff 90° lies between t = k + 4 and t + 12: all 4 windows
    assert st["turn_share"] == 0.5
    assert st["curvature_mean"] == pytest.approx(0.5 * 90.0 / 36.0)  # 90° over 6 s at 6 m/s, and 0
    assert st["stop_and_go"] == 0.0
    assert st["lane_distance_p50"] == pytest.approx(0.25)  # 0.5 m (cruise) and 0 (turner)
    assert st["onlane_moving_share"] == 1.0  # the standing boxes are 8-9 m from the lane
    assert st["cv_fde6"] == pytest.approx(4 * 12 * 0.01 / 16)  # exact except the jitter windows: 12 x 0.01 m
    assert st["fast_share"] == 0.5  # the cruiser's 4 windows of the 8 moving ones are faster than 8 m/s
    assert st["cv_fde6_fast"] == pytest.approx(0.0)  # and CV is exact on them
    assert st["cv_along6_fast"] == pytest.approx(0.0)


def test_stop_and_go_and_cv_error():
    v = np.r_[np.full(8, 8.0), np.zeros(T - 8)]  # 8 m/s, then a sudden stop
    x = np.r_[0.0, np.cumsum(v[:-1] * 0.5)]
    st = realism.statistics([_scene({"stopper": _track(np.stack([x, np.zeros(T)], axis=1))})])
    # windows start at 0..3: speed at t = start + 4 is 8 m/s, and every window's future holds the stop
    assert st["stop_and_go"] == 1.0
    cv = [abs((x[s + 4] + 12 * (x[s + 4] - x[s + 3])) - x[s + 16]) for s in range(4)]
    assert st["cv_fde6"] == pytest.approx(np.mean(cv))
    assert st["fast_share"] == 0.0 and np.isnan(st["cv_fde6_fast"])  # 8 m/s is not faster than 8 m/s


def test_fast_braking_falls_behind_cv():
    v = np.maximum(16.0 - 1.0 * np.arange(T) * 0.5, 0.0)  # 16 m/s at keyframe 0, braking at 1 m/s^2
    x = np.r_[0.0, np.cumsum(v[:-1] * 0.5)]
    st = realism.statistics([_scene({"braker": _track(np.stack([x, np.zeros(T)], axis=1))})])
    gap = [(x[s + 16] - (x[s + 4] + 12 * (x[s + 4] - x[s + 3]))) for s in range(4)]  # all behind CV
    assert st["fast_share"] == 1.0 and st["cv_along6_fast"] == pytest.approx(np.mean(gap)) and np.mean(gap) < -15
    # per band: every window is fast (> 8 m/s at t) and ends the 6 s 6 m/s slower, below 0.7x its speed: braking
    assert st["brake_share_fast"] == 1.0 and st["turn_share_fast"] == 0.0
    assert np.isnan(st["brake_share_slow"]) and np.isnan(st["cv_along6_slow"])  # no 2-8 m/s window


def test_gentle_slowing_is_not_braking():
    """10 m/s losing 0.25 m/s^2: at the end of the 6 s 8.5 m/s, above 0.7x: fast, not braking, behind CV."""
    v = 10.0 - 0.25 * np.arange(T) * 0.5
    x = np.r_[0.0, np.cumsum(v[:-1] * 0.5)]
    st = realism.statistics([_scene({"cruiser": _track(np.stack([x, np.zeros(T)], axis=1))})])
    assert st["fast_share"] == 1.0 and st["brake_share_fast"] == 0.0 and st["cv_along6_fast"] < 0


def _world_stats(tmp_path: Path, name: str, **params) -> dict[str, float]:
    root = tmp_path / name
    generate_world(root, scenes=3, grid=(4, 3), maps=("boston-seaport",), keyframes=30, **params)
    return realism.statistics(NuScenesSource(root).scenes())


def test_world_knobs_move_the_statistics(tmp_path):
    base = _world_stats(tmp_path, "base")
    centred = _world_stats(tmp_path, "centred", lateral_offset=0.0, lateral_drift=0.0, corner_cut=0.0, noise_bias=0.0)
    assert centred["lane_distance_p50"] < 0.5 * base["lane_distance_p50"]
    noisy = _world_stats(tmp_path, "noisy", fixed_when_stopped=0.0, stationary_noise=0.1, noise=0.3)
    assert base["noise_p50"] < 1e-9 < 0.1 < noisy["noise_p50"]  # fixed standing boxes vs jitter
    assert noisy["cv_fde6"] > base["cv_fde6"] + 1.0
    parked = _world_stats(tmp_path, "parked", parked=0.0)
    assert parked["stationary_share"] < base["stationary_share"] - 0.15
    assert parked["onlane_moving_share"] > base["onlane_moving_share"] + 0.1  # some parked cars stand at the lane edge
    assert base["moving_share"] > 0.05 and math.isfinite(base["turn_share"])


def test_world_parked_boxes_are_fixed(tmp_path):
    root = tmp_path / "w"
    generate_world(root, scenes=1, grid=(4, 3), maps=("boston-seaport",), keyframes=20, fixed_when_stopped=1.0)
    scene = next(iter(NuScenesSource(root).scenes()))
    standing = [t for t in scene.tracks.values() if t.is_vehicle and t.valid.all() and np.ptp(t.xy, axis=0).max() < 0.5]
    assert len(standing) >= 5 and all(np.ptp(t.xy, axis=0).max() == 0.0 for t in standing)


def _cli(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "mtpp.report.realism", *args], cwd=cwd, capture_output=True, text=True, timeout=300
    )


@pytest.mark.skipif(not REAL.is_dir(), reason="the shared real scenes are not here")
def test_command_prints_and_checks(tmp_path):
    generate_world(tmp_path / "w", scenes=2, grid=(4, 3), maps=("boston-seaport",), keyframes=30)
    out = _cli(f"small={tmp_path / 'w'}", f"real={REAL}", "--json", str(tmp_path / "r.json"), cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    assert "| moving share (> 3 m in 6 s) |" in out.stdout and "small / real" in out.stdout
    saved = json.loads((tmp_path / "r.json").read_text())
    stats = saved["sources"]
    assert saved["reference"] == "real" and "code/commit" in saved
    assert set(stats) == {"small", "real"} and stats["real"]["windows"] == 1651
    assert 0.2 < stats["real"]["moving_share"] < 0.3
    bad = _cli(f"noisy={tmp_path / 'w'}", f"real={REAL}", "--reference", "nope", cwd=tmp_path)
    assert bad.returncode == 2 and "--reference 'nope'" in bad.stderr
    missing = _cli(str(tmp_path / "absent"), cwd=tmp_path)
    assert missing.returncode == 2 and "absent: not a folder" in missing.stderr


@pytest.mark.skipif(not REAL.is_dir(), reason="the shared real scenes are not here")
def test_default_world_over_world_seeds(tmp_path):
    """--world sets the default world's parameters and --world-seeds gives a column per world seed: their own
    worlds (other statistics), each the world `generate_world` makes with that seed."""
    small = ["scenes=3", "grid=[4,3]", "maps=[boston-seaport]", "keyframes=30"]  # _world_stats's world
    args = ("default", f"real={REAL}", "--data-dir", str(tmp_path), "--json", str(tmp_path / "r.json"))
    out = _cli(*args, "--world", *small, "--world-seeds", "0", "1", cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    assert "default-seed0 / real" in out.stdout and "default-seed1 / real" in out.stdout
    stats = json.loads((tmp_path / "r.json").read_text())["sources"]
    assert set(stats) == {"default-seed0", "default-seed1", "real"}
    assert stats["default-seed0"]["windows"] != stats["default-seed1"]["windows"]
    for seed in (0, 1):
        own = _world_stats(tmp_path, f"seed{seed}", seed=seed)  # the same small world, generated directly
        assert stats[f"default-seed{seed}"]["windows"] == own["windows"]
        assert stats[f"default-seed{seed}"]["moving_share"] == pytest.approx(own["moving_share"])
    bad = _cli("default", "--data-dir", str(tmp_path), "--world", "speed=fast", cwd=tmp_path)
    assert bad.returncode == 2 and bad.stderr.startswith("mtpp: error: --world speed") and "Traceback" not in bad.stderr


@pytest.mark.slow
@pytest.mark.skipif(not REAL.is_dir(), reason="the shared real scenes are not here")
def test_default_world_is_within_bounds_of_the_real_scenes(tmp_path):
    """Every bounded statistic of the default world is inside its bounds but the known misses of its speed bands:
    the fast band brakes more often than the real scenes' (1.50x) and the slow band less (0.70x, just outside).
    The round-2 world that meets them (experiment=real_world_round2) transferred worse (docs/data.md). The test
    fails if another statistic leaves its bounds or one of these enters them (then drop it from the list)."""
    out = _cli("default", f"real={REAL}", "--check", "--data-dir", str(tmp_path), cwd=tmp_path)
    outside = out.stderr.split("outside the bounds:")[-1] if "outside the bounds:" in out.stderr else ""
    assert {k.split()[0] for k in re.findall(r"default: (\w+ [\d.]+x)", outside)} == {
        "brake_share_fast",
        "brake_share_slow",
    }, out.stdout + out.stderr
