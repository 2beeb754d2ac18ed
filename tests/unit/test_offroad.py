"""Off-road rate: offroad_flags on hand-built geometry, the metric's states, and (slow) the devkit's
raster OffRoadRate on a synthetic world."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from shapely.geometry import Polygon, box

from mtpp.metrics.offroad import OffRoadRate, offroad_flags


class FakeCache:
    """Scene 0: an L-shaped road; scene 1: a square; scene 2: no drivable geometry."""

    def __init__(self):
        self.geoms = [Polygon([(0, 0), (100, 0), (100, 10), (10, 10), (10, 100), (0, 100)]), box(-5, -5, 5, 5), None]

    def drivable(self, scene: int):
        return self.geoms[scene]


def naive_flags(paths, scene_idx, cache):
    from shapely.geometry import Point

    out = []
    for p, s in zip(paths, scene_idx):
        g = cache.drivable(int(s))
        out.append(None if g is None else any(not g.contains(Point(x, y)) for x, y in p))
    return out


def test_flags_on_hand_built_geometry():
    t = np.arange(1, 7, dtype=np.float64)[:, None]  # (6, 1)
    paths = np.stack(
        [
            np.c_[5 + 10 * t[:, 0], np.full(6, 5.0)],  # along the horizontal leg: on road
            np.c_[np.full(6, 5.0), 5 + 10 * t[:, 0]],  # up the vertical leg: on road
            np.c_[5 + 10 * t[:, 0], 5 + 10 * t[:, 0]],  # diagonal: cuts the corner into the inside of the L
            np.c_[np.full(6, 5.0), 5 + 20 * t[:, 0]],  # leaves the vertical leg at y > 100
            np.c_[np.zeros(6), np.zeros(6)],  # scene 1: standing in the square
            np.c_[t[:, 0], np.zeros(6)],  # scene 1: reaches x = 6 > 5
            np.c_[np.zeros(6), np.zeros(6)],  # scene 2: unknown
            np.c_[np.full(6, 5.0), np.r_[5.0, np.nan, 5.0, 5.0, 5.0, 5.0]],  # NaN point: outside
        ]
    )
    scene = np.array([0, 0, 0, 0, 1, 1, 2, 0])
    cache = FakeCache()
    offroad, known = offroad_flags(paths, scene, cache)
    assert offroad.tolist() == [False, False, True, True, False, True, False, True]
    assert known.tolist() == [True] * 6 + [False, True]
    naive = naive_flags(paths[:7], scene[:7], cache)
    assert [bool(o) if k else None for o, k in zip(offroad[:7], known[:7])] == naive

    m = OffRoadRate()
    m.update(torch.from_numpy(offroad[:4]), torch.from_numpy(known[:4]))
    m.update(torch.from_numpy(offroad[4:]), torch.from_numpy(known[4:]))
    assert m.compute().item() == pytest.approx(4 / 7)
    assert m.excluded.item() == 1 and m.count.item() == 7
    m.reset()
    with pytest.warns(UserWarning, match="before the ``update``"):
        assert np.isnan(m.compute().item())


def test_flags_random_against_naive_loop():
    rng = np.random.default_rng(0)
    paths = rng.uniform(-10, 110, size=(200, 12, 2)) * rng.uniform(0, 1, size=(200, 1, 1))
    scene = rng.integers(0, 3, 200)
    cache = FakeCache()
    offroad, known = offroad_flags(paths, scene, cache)
    assert [bool(o) if k else None for o, k in zip(offroad, known)] == naive_flags(paths, scene, cache)
    assert 0 < offroad[known].mean() < 1


def test_metric_validates_and_merges():
    m = OffRoadRate()
    with pytest.raises(ValueError, match="bool"):
        m.update(torch.tensor([1, 0]))
    with pytest.raises(ValueError, match="known"):
        m.update(torch.tensor([True, False]), torch.tensor([True]))
    m.update(torch.tensor([True, False, False, False]))  # known defaults to all
    other = OffRoadRate()
    other.update(torch.tensor([True, True]), torch.tensor([True, False]))
    m.merge_state(other)
    assert m.compute().item() == pytest.approx(2 / 5)
    assert OffRoadRate.higher_is_better is False and OffRoadRate.full_state_update is False
    with pytest.raises(ValueError, match="expected paths"):
        offroad_flags(np.zeros((3, 12)), np.zeros(3, int), FakeCache())


@pytest.mark.slow
def test_agrees_with_devkit_offroad_rate(tiny_world, tmp_path):
    """Our exact polygon test vs the devkit's 10 px/m raster (4 whole maps, ~3 GB, seconds)."""
    from nuscenes import NuScenes
    from nuscenes.eval.prediction.data_classes import Prediction
    from nuscenes.eval.prediction.metrics import OffRoadRate as DevkitOffRoadRate
    from nuscenes.eval.prediction.metrics import RowMean
    from nuscenes.prediction import PredictHelper

    from mtpp.data.datamodule import MTPPDataModule
    from mtpp.data.samples import frame_to_world
    from mtpp.export_challenge import sample_token_lookup
    from mtpp.predictions import ground_truth_world, sample_keys

    dm = MTPPDataModule(
        source={"_target_": "mtpp.sources.NuScenesSource", "dataroot": str(tiny_world), "version": "v1.0-trainval"},
        process={"smoothing": False},
        cache_dir=str(tmp_path / "cache"),
        process_workers=1,
    )
    dm.prepare_data()
    dm.setup()
    rows = np.arange(len(dm.cache))
    a = dm.cache.arrays
    hist = np.asarray(a["history"][rows], np.float64)  # (N, H, 2) frame
    t = np.arange(1, 13, dtype=np.float64)[None, :, None]
    cv = hist[:, -1, None] + (hist[:, -1] - hist[:, -2])[:, None] * t  # (N, 12, 2)
    v = hist[:, -1] - hist[:, -2]  # (N, 2) m per step
    side = np.where(np.linalg.norm(v, axis=1, keepdims=True) > 0.05, v[:, ::-1] * [-1, 1], [0.0, 1.0])
    side /= np.linalg.norm(side, axis=1, keepdims=True)  # (N, 2) unit, left of the heading
    drift = cv + 1.5 * side[:, None] * t  # 1.5 m/step sideways: 18 m off at 6 s
    methods = {
        "ground truth": ground_truth_world(dm.cache, rows),
        "cv": frame_to_world(cv, a["origin"][rows], a["rotation"][rows]),
        "cv + drift": frame_to_world(drift, a["origin"][rows], a["rotation"][rows]),
    }

    helper = PredictHelper(NuScenes(version="v1.0-trainval", dataroot=str(tiny_world), verbose=False))
    devkit = DevkitOffRoadRate(helper, [RowMean()])
    lookup = sample_token_lookup(helper)
    keys = sample_keys(dm.cache, rows)
    tokens = [(inst, lookup[(scene, kf)]) for scene, inst, kf in keys]
    report = {}
    for name, paths in methods.items():
        ours, known = offroad_flags(paths, np.asarray(a["scene"])[rows], dm.cache)
        assert known.all()
        theirs = np.array(
            [devkit(None, Prediction(inst, tok, p[None], np.ones(1)))[0] > 0 for (inst, tok), p in zip(tokens, paths)]
        )
        report[name] = (ours.mean(), theirs.mean(), (ours == theirs).mean())
        print(
            f"{name}: {len(rows)} samples, off-road ours {ours.mean():.4f} devkit {theirs.mean():.4f}, "
            f"per-sample agreement {(ours == theirs).mean():.4f}"
        )
    for name, (ours, theirs, agree) in report.items():
        assert abs(ours - theirs) < 0.02, name
        assert agree > 0.97, name
    assert report["cv + drift"][0] > 0.5 > 0.2 > report["cv"][0]
