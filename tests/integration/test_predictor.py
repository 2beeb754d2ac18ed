"""Predictor: online inference equals the training pipeline (process_scene -> cache -> SampleDataset ->
MTPPModule.forward) mapped to world coordinates, on a hand-built scene and a real Lightning checkpoint; histories of
the wrong shape end in one line (fault injection, tests/faults.py)."""

from __future__ import annotations

import lightning as L
import numpy as np
import pytest
import torch
from conftest import TINY_MODEL
from faults import error
from shapely.geometry import box
from torch.utils.data import DataLoader

from mtpp.data.batch import Batch
from mtpp.data.cache import SampleCache, build_cache
from mtpp.data.dataset import SampleDataset
from mtpp.data.lane_geometry import OFF_LANE
from mtpp.data.samples import ProcessConfig, scene_bounds
from mtpp.data.smoothing import filter_track
from mtpp.domain import LaneGraph, Scene, Track
from mtpp.errors import ConfigError, DataError
from mtpp.models import MTPPModule
from mtpp.predictor import HISTORY_NOT_FINITE, HISTORY_TOO_SHORT, Predictor

R = 16  # raster px
CFG = dict(raster_size=R, raster_extent=32.0, raster_resolution=0.5)
NOW = 10  # the keyframe all agents are predicted at


def road_scene(T: int = 40) -> Scene:
    """Two eastbound lanes (y 0, 3.5), one westbound (y -3.5), 400 m in 40 m chunks; three moving cars
    (one per lane, the east one on y=0 slowly drifting), one parked 9 m off every lane."""
    lanes, succ = {}, {}
    for lane_y, sign, tag in [(0.0, 1, "e0"), (3.5, 1, "e1"), (-3.5, -1, "w0")]:
        ids = []
        for k in range(10):
            xs = np.arange(k * 40.0, (k + 1) * 40.0 + 1e-9, 1.0)
            line = np.stack([xs, np.full_like(xs, lane_y)], 1)
            ids.append(f"{tag}-{k}")
            lanes[ids[-1]] = line if sign > 0 else line[::-1].copy()
        order = ids if sign > 0 else ids[::-1]
        succ.update({a: [b] for a, b in zip(order[:-1], order[1:])})
    ts = np.arange(T) * 0.5
    ones, nan = np.ones(T, bool), np.full(T, np.nan)

    rng = np.random.default_rng(1)

    def car(x, y):  # with annotation noise, so that the causal filter changes every input
        return Track(
            xy=np.stack([x, y], 1) + rng.normal(0, 0.05, (T, 2)), valid=ones, heading=nan, category="vehicle.car"
        )

    tracks = {
        "east": car(20 + 10 * ts, 0.02 * ts**2),
        "east2": car(60 + 7 * ts, np.full(T, 3.5)),
        "west": car(380 - 9 * ts, np.full(T, -3.5)),
        "parked": Track(xy=np.tile([100.0, 9.0], (T, 1)), valid=ones, heading=np.zeros(T), category="vehicle.car"),
    }
    return Scene(
        name="scene-0001",
        map_name="boston-seaport",
        dt=0.5,
        timestamps=ts,
        tracks=tracks,
        lanes=LaneGraph(lanes, succ, {}),
        drivable=box(-5, -6, 405, 6),
    )


def random_batch(b: int, seed: int) -> Batch:
    g = torch.Generator().manual_seed(seed)
    return Batch(
        history=torch.randn(b, 5, 2, generator=g),
        features=torch.randn(b, 5, 6, generator=g),
        future=torch.randn(b, 12, 2, generator=g).cumsum(1),
        lanes=torch.randn(b, 3, 18, 2, generator=g).cumsum(2),
        lane_mask=torch.ones(b, 3, dtype=torch.bool),
        lane_label=torch.ones(b, dtype=torch.long),
        raster=torch.rand(b, 1, R, R, generator=g),
        origin=torch.zeros(b, 2, dtype=torch.float64),
        rotation=torch.zeros(b, dtype=torch.float64),
        index=torch.arange(b),
    )


@pytest.fixture(scope="module", params=["lane", "map"])
def checkpoint(request, tmp_path_factory):
    """A tiny MTPPModule after one real optimizer step, saved by a lightning.Trainer."""
    torch.manual_seed(0)
    module = MTPPModule(map_encoder=request.param, decoding="ar", **{**TINY_MODEL, "decoder_layers": 2}, raster_size=R)
    loader = DataLoader([random_batch(4, i) for i in range(2)], batch_size=None)
    folder = tmp_path_factory.mktemp(f"ckpt-{request.param}")
    trainer = L.Trainer(
        max_steps=1,
        accelerator="cpu",
        logger=False,
        enable_checkpointing=False,
        default_root_dir=folder,
        enable_progress_bar=False,
        enable_model_summary=False,
    )
    trainer.fit(module, loader)
    path = folder / "model.ckpt"
    trainer.save_checkpoint(path)
    return path


def training_pipeline(scene: Scene, cfg: ProcessConfig, module: MTPPModule, tmp_path) -> dict[str, np.ndarray]:
    """{instance: (3, T, 2) world paths} at keyframe NOW through the cache, the dataset and forward."""
    cache = SampleCache(build_cache([scene], cfg, tmp_path / "cache", source={}, num_workers=1))
    ds = SampleDataset(cache, np.arange(len(cache)))
    rows = [i for i in range(len(cache)) if cache.sample_id(i)[2] == NOW]
    batch = Batch.collate([ds[i] for i in rows])
    with torch.no_grad():
        out = module.eval()(batch)
    rot, origin = batch.rotation.numpy(), batch.origin.numpy()
    c, s = np.cos(rot), np.sin(rot)
    rmat = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)  # (B, 2, 2)
    world = np.einsum("bij,bktj->bkti", rmat, out.paths.double().numpy()) + origin[:, None, None]
    return {cache.sample_id(r)[1]: (world[i], out.probs[i].numpy()) for i, r in enumerate(rows)}


def histories(scene: Scene) -> dict[str, np.ndarray]:
    """Each agent's whole observed past up to NOW, as an online tracker has it."""
    return {k: t.xy[: NOW + 1] for k, t in scene.tracks.items()}


@pytest.mark.parametrize("frame", ["translation", "heading"])
def test_predict_equals_training_pipeline(checkpoint, frame, tmp_path):
    scene = road_scene()
    cfg = ProcessConfig(frame=frame, **CFG)
    predictor = Predictor.from_checkpoint(checkpoint, process=cfg.to_dict())
    want = training_pipeline(scene, cfg, predictor.module, tmp_path)
    assert set(want) == {"east", "east2", "west"}
    predictor.set_map(
        scene.lanes.centerlines,
        scene.lanes.successors,
        scene.drivable,
        raster_bounds=scene_bounds(scene, cfg.raster_extent),
    )
    hist = histories(scene)
    hist["short"] = scene.tracks["east"].xy[:3]
    hist["broken"] = np.where(np.arange(5)[:, None] == 2, np.nan, scene.tracks["east"].xy[:5])
    got = predictor.predict(hist)
    assert list(got) == list(hist)
    for agent, (paths, probs) in want.items():
        p = got[agent]
        assert not p.dropped and p.paths.shape == (3, 12, 2) and p.probs.shape == (3,)
        np.testing.assert_allclose(p.paths, paths, atol=1e-5, rtol=0)
        np.testing.assert_allclose(p.probs, probs, atol=1e-6, rtol=0)
        assert p.lanes.shape == (3, 18, 2) and p.lane_mask[1]
        # lanes are world coordinates: the middle lane starts near the agent's current position
        assert np.linalg.norm(p.lanes[1, 0] - hist[agent][-1]) < 5.0
        assert np.isnan(p.lanes[~p.lane_mask]).all()
    assert got["west"].lane_mask.tolist() == [False, True, False]  # the only westbound lane
    assert got["parked"].reason == OFF_LANE and got["parked"].paths is None
    assert got["short"].reason == HISTORY_TOO_SHORT and got["broken"].reason == HISTORY_NOT_FINITE


def test_default_inputs_are_the_causal_filter_of_the_past(checkpoint):
    scene = road_scene()
    rng = np.random.default_rng(0)
    noisy = {k: v + rng.normal(0, 0.2, v.shape) for k, v in histories(scene).items() if k != "parked"}
    filtered = Predictor.from_checkpoint(checkpoint, **CFG)
    plain = Predictor.from_checkpoint(checkpoint, **{**CFG, "smoothing": "none"})
    for p in (filtered, plain):
        p.set_map(scene.lanes.centerlines, scene.lanes.successors, scene.drivable)
    got = filtered.predict(noisy)
    want = plain.predict({k: filter_track(v, np.ones(len(v), bool), 0.5) for k, v in noisy.items()})
    raw = plain.predict(noisy)
    for k in noisy:
        np.testing.assert_allclose(got[k].paths, want[k].paths, atol=1e-9)
        assert np.abs(got[k].paths - raw[k].paths).max() > 1e-4  # the filter really changed the inputs


def test_map_is_built_once_per_centerline_set(checkpoint):
    scene = road_scene()
    predictor = Predictor.from_checkpoint(checkpoint, **CFG)
    with pytest.raises(ConfigError, match="set_map"):
        predictor.predict(histories(scene))
    lines = scene.lanes.centerlines
    predictor.predict(histories(scene), lines, scene.lanes.successors, scene.drivable)
    first = predictor.map
    predictor.predict(histories(scene), lines, scene.lanes.successors, scene.drivable)
    assert predictor.map is first
    predictor.predict(histories(scene), dict(lines), scene.lanes.successors, scene.drivable)
    assert predictor.map is not first


def test_settings_must_match_the_model(checkpoint):
    with pytest.raises(ConfigError, match="points_ahead"):
        Predictor.from_checkpoint(checkpoint, **CFG, points_ahead=10)
    with pytest.raises(TypeError):
        Predictor.from_checkpoint(checkpoint, no_such_setting=1)


def test_naive_and_exported_match_cached(checkpoint, tmp_path):
    scene = road_scene()
    predictor = Predictor.from_checkpoint(checkpoint, **CFG)
    predictor.set_map(scene.lanes.centerlines, scene.lanes.successors, scene.drivable)
    hist = histories(scene)
    want = predictor.predict(hist)
    predictor.use_eager(incremental=False)
    naive = predictor.predict(hist)
    if predictor.need_raster:  # ~20 s of tracing; model=map is exported by benchmarks/bench_inference.py --map map
        return
    predictor.export(tmp_path / "net.pt2")
    reloaded = Predictor.from_checkpoint(checkpoint, **CFG)
    reloaded.set_map(scene.lanes.centerlines, scene.lanes.successors, scene.drivable)
    reloaded.load_exported(tmp_path / "net.pt2")
    exported, single = reloaded.predict(hist), reloaded.predict({"east": hist["east"]})
    for got in (naive, exported):
        for k in ("east", "east2", "west"):
            np.testing.assert_allclose(got[k].paths, want[k].paths, atol=1e-4)
            np.testing.assert_allclose(got[k].probs, want[k].probs, atol=1e-6)
    np.testing.assert_allclose(single["east"].paths, want["east"].paths, atol=1e-4)


# ---- Predictor inputs ------------------------------------------------------------------------------------
def test_predictor_wrong_shapes():
    pred = Predictor(MTPPModule(**TINY_MODEL, plot_every_n_epochs=0).eval())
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


# ---- Predictor files: one line naming the file, as the CLIs --------------------------------------------------
def test_predictor_files_that_are_not_ours(checkpoint, tmp_path):
    """Fault injection: Predictor.from_checkpoint and load_exported on a missing, truncated, foreign or empty file
    (or a folder) raise one DataError naming the file, never the zip reader's or the unpickler's own error."""
    junk, empty, cut = tmp_path / "junk.ckpt", tmp_path / "empty.ckpt", tmp_path / "cut.ckpt"
    junk.write_bytes(b"not a checkpoint at all")
    empty.write_bytes(b"")
    cut.write_bytes(checkpoint.read_bytes()[:2000])
    trajectron = tmp_path / "trajectron.ckpt"  # the layout of mtpp.baselines.trajectron.fit's checkpoints
    torch.save({"state_dict": {"VEHICLE/node_history_encoder.weight": torch.zeros(2)}, "hyperparams": {}}, trajectron)
    cases = {
        "missing file": (tmp_path / "nope.ckpt", "no such checkpoint file"),
        "folder": (tmp_path, "is a folder"),
        "not a checkpoint": (junk, "not a readable checkpoint"),
        "empty file": (empty, "not a readable checkpoint"),
        "truncated checkpoint": (cut, "not a readable checkpoint"),
        "Trajectron++ checkpoint": (trajectron, "not an MTPP checkpoint"),
    }
    for case, (path, why) in cases.items():
        with pytest.raises(DataError) as e:
            Predictor.from_checkpoint(path)
        error(f"Predictor.from_checkpoint of a {case}", e, str(path), why)
    predictor = Predictor.from_checkpoint(checkpoint, **CFG)
    for case, (path, why) in {
        "missing program": (tmp_path / "nope.pt2", "no such file"),
        "folder": (tmp_path, "is a folder"),
        "checkpoint, not a program": (checkpoint, "not a program saved by Predictor.export"),
        "empty program": (empty, "not a program saved by Predictor.export"),
        "junk program": (junk, "not a program saved by Predictor.export"),
    }.items():
        with pytest.raises(DataError) as e:
            predictor.load_exported(path)
        error(f"Predictor.load_exported of a {case}", e, str(path), why)
    assert predictor._program is None  # still the eager network


def test_a_lane_prior_network_predicts_but_is_not_exported():
    """model.lane_prior: a band that chose LANE_CV is computed with shapely, outside torch: Predictor.predict runs,
    Predictor.export is refused in one line (a network whose bands all kept CV exports as before)."""
    from mtpp.errors import ConfigError

    kw = dict(prior="cv", offset_scale=True, lane_prior=True, plot_every_n_epochs=0)
    module = MTPPModule(**{**TINY_MODEL, "map_encoder": "lane", **kw}).eval()
    pred = Predictor(module)
    with torch.no_grad():
        module.net.residual.lane_weight.fill_(1.0)
    lane = {"L": np.stack([np.arange(0, 200.0, 1.0), np.zeros(200)], 1)}
    xy = np.stack([np.arange(10.0), np.zeros(10)], 1)
    assert np.isfinite(pred.predict({"a": xy}, lane)["a"].paths).all()
    with pytest.raises(ConfigError, match=r"^Predictor.export: this network's model.lane_prior path"):
        pred.export()
