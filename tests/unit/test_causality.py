"""Causality: a sample's inputs, and every prediction made from them, use only observations at or before its
current keyframe. Positions after keyframe K are edited in a copy of a scene (a synthetic world read by the
devkit, and a real ScenarioNet pickle); every sample whose current keyframe is < K must then be unchanged,
while the paper-literal whole-track smoothing (`smoothing=track`) must fail the same check."""

from __future__ import annotations

import copy
import pickle
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import TINY_MODEL

from mtpp.baselines.evaluate import baseline_paths
from mtpp.data.batch import Batch
from mtpp.data.cache import SampleCache, build_cache
from mtpp.data.dataset import SampleDataset
from mtpp.data.samples import ProcessConfig
from mtpp.data.smoothing import filter_matrix, filter_track, kf_filter_filterpy
from mtpp.models import MTPPModule

INPUTS = ("history", "lanes", "lane_mask", "origin", "rotation", "raster")
CFG = ProcessConfig(raster_size=16, raster_extent=32.0)
K = 14  # keyframes >= K are edited


def test_filter_matrix_is_lower_triangular_and_matches_filterpy():
    M = filter_matrix(20, 0.5, 1.0, 0.3)
    assert np.array_equal(M, np.tril(M))
    rng = np.random.default_rng(0)
    z = np.cumsum(rng.normal(0, 1, (20, 2)), 0) + 100.0
    np.testing.assert_allclose(filter_track(z, np.ones(20, bool)), kf_filter_filterpy(z), atol=1e-8)
    z2 = z.copy()
    z2[12:] += 5.0  # the future changes
    np.testing.assert_array_equal(filter_track(z2, np.ones(20, bool))[:12], filter_track(z, np.ones(20, bool))[:12])


def _edit_after(scene, k: int, rng: np.random.Generator):
    """A copy of the scene whose track positions at keyframes >= k are moved by up to 5 m."""
    out = copy.deepcopy(scene)
    for tr in out.tracks.values():
        tr.xy[k:] += rng.uniform(-5, 5, tr.xy[k:].shape)
    return out


def _by_key(cache: SampleCache) -> dict[tuple[str, int], int]:
    a = cache.arrays
    return {(cache.meta["instances"][i], int(t)): r for r, (i, t) in enumerate(zip(a["instance"], a["keyframe"]))}


def _tiny_model() -> MTPPModule:
    torch.manual_seed(0)
    return MTPPModule(map_encoder="lane", decoding="ar", **TINY_MODEL, raster_size=16).eval()


def _predictions(cache: SampleCache, rows: list[int], model: MTPPModule) -> dict[str, np.ndarray]:
    ds = SampleDataset(cache, np.arange(len(cache)))
    batch = Batch.collate([ds[r] for r in rows])
    with torch.no_grad():
        out = model(batch)
    return {
        "cv": baseline_paths("cv", batch).numpy(),
        "kalman": baseline_paths("kalman", batch).numpy(),
        "mtpp": out.paths.numpy(),
        "probs": out.probs.numpy(),
    }


def _changed_inputs(scene, edited, cfg: ProcessConfig, tmp_path: Path) -> tuple[int, list[str]]:
    """(samples compared, names of the inputs or predictions that differ) for current keyframes < K."""
    a = SampleCache(build_cache([scene], cfg, tmp_path / "a", source={}, num_workers=1))
    b = SampleCache(build_cache([edited], cfg, tmp_path / "b", source={}, num_workers=1))
    ka, kb = _by_key(a), _by_key(b)
    early_a, early_b = {k for k in ka if k[1] < K}, {k for k in kb if k[1] < K}
    changed = [] if early_a == early_b else ["kept samples"]
    early = sorted(early_a & early_b)
    ra, rb = [ka[k] for k in early], [kb[k] for k in early]
    changed += [f for f in INPUTS if not np.array_equal(a.arrays[f][ra], b.arrays[f][rb])]
    model = _tiny_model()
    pa, pb = _predictions(a, ra, model), _predictions(b, rb, model)
    changed += [f"prediction:{m}" for m in pa if not np.array_equal(pa[m], pb[m])]
    late = [k for k in early if k[1] + cfg.future_steps >= K]  # their futures were edited
    assert late and not np.array_equal(
        a.arrays["future"][[ka[k] for k in late]], b.arrays["future"][[kb[k] for k in late]]
    )
    return len(early), changed


@pytest.fixture(scope="module")
def world_scene(tiny_world):
    from mtpp.sources.nusc import NuScenesSource

    scenes = list(NuScenesSource(tiny_world).scenes())
    return max(scenes, key=lambda s: len(s.tracks))


def test_world_inputs_before_k_ignore_the_future(world_scene, tmp_path):
    edited = _edit_after(world_scene, K, np.random.default_rng(0))
    n, changed = _changed_inputs(world_scene, edited, CFG, tmp_path / "filter")
    assert n > 20 and changed == []
    _, changed_raw = _changed_inputs(world_scene, edited, replace(CFG, smoothing="none"), tmp_path / "none")
    assert changed_raw == []


def test_whole_track_smoothing_fails_the_same_check(world_scene, tmp_path):
    edited = _edit_after(world_scene, K, np.random.default_rng(0))
    _, changed = _changed_inputs(world_scene, edited, replace(CFG, smoothing="track"), tmp_path)
    assert {"history", "origin", "prediction:cv", "prediction:mtpp"} <= set(changed)


SCENARIONET = Path(__file__).parents[3] / "shared" / "data" / "nuscenes-mini-scenarionet"


@pytest.mark.skipif(not SCENARIONET.is_dir(), reason="shared ScenarioNet scenes not found")
def test_scenarionet_pickle_edited_after_k(tmp_path):
    from mtpp.sources.scenarionet import ScenarioNetSource

    src_file = SCENARIONET / "sd_nuscenes_v1.0-mini_scene-0061.pkl"
    with src_file.open("rb") as f:
        raw = pickle.load(f)
    rng = np.random.default_rng(1)
    for track in raw["tracks"].values():
        pos = track["state"]["position"]
        pos[5 * K :, :2] += rng.uniform(-5, 5, pos[5 * K :, :2].shape)  # 10 Hz rows of keyframes >= K
    (tmp_path / "orig").mkdir()
    (tmp_path / "edit").mkdir()
    (tmp_path / "orig" / src_file.name).write_bytes(src_file.read_bytes())
    with (tmp_path / "edit" / src_file.name).open("wb") as f:
        pickle.dump(raw, f)
    scene = next(ScenarioNetSource(tmp_path / "orig").scenes())
    edited = next(ScenarioNetSource(tmp_path / "edit").scenes())
    assert not np.array_equal(scene.tracks["ego"].xy[K:], edited.tracks["ego"].xy[K:])
    cfg = replace(CFG, raster_size=0)
    n, changed = _changed_inputs(scene, edited, cfg, tmp_path / "filter")
    assert n > 10 and changed == []
