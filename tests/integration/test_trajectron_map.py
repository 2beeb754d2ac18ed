"""Trajectron++ with a map (`--map`, the official int_ee_me): the raster of our map on hand-built geometry (pixels set
exactly inside the lane, the homography's pixel of a known point), the package's crop of it around an agent (its
heading, and an extent that does not matter), the hyperparameters (int_ee_me = int_ee + the map keys), and a 4-iteration
`train --map` on the tiny world: its predictions of exactly MTPP's test samples, `predict` with its map, causality,
crossval, and one-line refusals of a run of the other kind. A run without `--map` keeps int_ee's hyperparameters."""

from __future__ import annotations

import copy
import json

import numpy as np
import pytest
import shapely
import torch

from mtpp.baselines.trajectron import compat
from mtpp.baselines.trajectron.config import HYPERPARAMS, hyperparams
from mtpp.baselines.trajectron.scene_map import LAYERS, PX_PER_M, rasterize
from mtpp.domain import LaneGraph, Scene

needs_tt = pytest.mark.skipif(not compat.available(), reason="the `trajectron` package is not installed: make install")

TRAIN = ["--batch-size", "16", "--val-every", "2", "--threads", "1", "--min-iters", "0"]
PATCH = [50, 10, 50, 90]  # official map_encoder.VEHICLE.patch_size: px left, behind, right, ahead


def hand_scene(lines: dict[str, np.ndarray], drivable=None) -> Scene:
    return Scene("hand", "none", 0.5, np.arange(3) * 0.5, {}, LaneGraph(lines), drivable)


def pixel_centres(raster) -> np.ndarray:
    """(nx, ny, 2) scene-local metres of every pixel centre, from the raster's corner (module convention)."""
    _, nx, ny = raster.data.shape
    ix, iy = np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij")
    return np.stack([(raster.corner[0] + ix + 0.5), (raster.corner[1] + iy + 0.5)], axis=-1) / PX_PER_M


def test_raster_of_a_straight_lane_is_set_exactly_inside_its_width():
    """A lane along x without polygon: drivable within 1.75 m of it (ScenarioNet's 3.5 m corridor), its edges within a
    pixel of 1.75 m, its centreline within a pixel of 0; a given drivable polygon replaces the corridor."""
    offset = np.array([990.0, 480.0])
    scene = hand_scene({"a": np.array([[1000.0, 500.0], [1100.0, 500.0]])})
    r = rasterize(scene, offset)
    assert r.data.shape[0] == len(LAYERS) == 3 and r.data.dtype == np.uint8 and set(np.unique(r.data)) == {0, 255}
    c = pixel_centres(r) + offset  # (nx, ny, 2) world
    d = np.abs(c[..., 1] - 500.0)  # (nx, ny) m to the centreline
    inner = (c[..., 0] > 1001) & (c[..., 0] < 1099)  # away from the round caps (shapely's are polygons)
    line = 1.0 / PX_PER_M  # half of the 2 px line width; no pixel centre lies on a threshold (they sit at k/3 + 1/6)
    np.testing.assert_array_equal(r.data[0][inner] == 255, d[inner] < 1.75)
    np.testing.assert_array_equal(r.data[1][inner] == 255, np.abs(d[inner] - 1.75) < line)
    np.testing.assert_array_equal(r.data[2][inner] == 255, d[inner] < line)
    cols = inner.any(axis=1)  # (nx,) columns of the lane's straight part
    assert cols.sum() == 3 * 98 and ((r.data[0][cols] == 255).sum(axis=1) == 10).all()  # 10 centres in 3.5 m
    assert ((r.data[2][cols] == 255).sum(axis=1) == 2).all()  # the centreline: 2 px, as the devkit's lines
    assert not r.data[:, ~inner & ((c[..., 0] < 998) | (c[..., 0] > 1102))].any()  # nothing beyond the lane's ends
    # the homography takes a known point to the pixel that holds it: 3 p - corner, which the package truncates
    p = np.array([1050.2, 501.0]) - offset  # local (60.2, 21.0)
    ij = (r.homography @ np.array([p[0], p[1], 1.0]))[:2]
    np.testing.assert_allclose(ij, 3 * p - r.corner)
    i, j = ij.astype(int)
    np.testing.assert_allclose(pixel_centres(r)[i, j], [180.5 / 3, 63.5 / 3])  # the pixel [60, 60.33) x [21, 21.33)
    assert r.data[0, i, j] == 255 and r.data[2, i, j] == 0  # 1 m off the centreline: drivable, no centreline
    area = shapely.box(1000, 495, 1100, 505)  # a source's drivable area (wider than the lane)
    r2 = rasterize(hand_scene(scene.lanes.centerlines, area), offset)
    c2 = pixel_centres(r2) + offset
    np.testing.assert_array_equal(r2.data[0] == 255, shapely.contains_xy(area, c2[..., 0], c2[..., 1]))
    dx, dy = r.corner - r2.corner  # the lattices are aligned: r2 covers r
    lines = np.zeros_like(r2.data[1:])
    lines[:, dx : dx + r.data.shape[1], dy : dy + r.data.shape[2]] = r.data[1:]
    np.testing.assert_array_equal(r2.data[1:], lines)  # same lanes, same lines, wherever the extent ends


def test_raster_extent_covers_the_points_and_refuses_a_huge_map():
    from mtpp.errors import DataError

    scene = hand_scene({"a": np.array([[0.0, 0.0], [50.0, 0.0]])})
    r = rasterize(scene, np.zeros(2), np.array([[-30.0, 40.0]]))
    lo = (r.corner + 0.5) / PX_PER_M
    hi = (r.corner + np.array(r.data.shape[1:]) - 0.5) / PX_PER_M
    assert lo[0] < -30 and hi[1] > 40 and hi[0] > 50 and lo[1] < -1.75
    with pytest.raises(DataError, match="scene hand: its map raster for Trajectron.. would be"):
        rasterize(scene, np.zeros(2), np.array([[5000.0, 0.0]]))


@needs_tt
@pytest.mark.parametrize("heading_deg", [0.0, 90.0, 200.0])
def test_crop_is_in_the_agents_frame_and_the_same_for_any_extent(heading_deg):
    """The package's crop of our raster around an agent on a straight road, heading along it, with a side street to
    its left 15 m ahead: the road ahead is at the patch's centre column, the side street to the left only. Rows run
    forward (10 px behind, 90 ahead), columns to the left (50 px each side); a larger raster gives the same crop."""
    tt = compat.load()
    from mtpp.baselines.trajectron.scene_map import geometric_map

    a = np.deg2rad(heading_deg)
    R = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    at = np.array([700.0, 300.0])
    lanes = {
        "road": np.array([[-60.0, 0.0], [60.0, 0.0]]) @ R.T + at,
        "side": np.array([[15.0, 0], [15, 40]]) @ R.T + at,
    }
    scene, offset = hand_scene(lanes), np.array([650.0, 250.0])
    crops = []
    for points in (None, np.array([[-400.0, 900.0]])):
        gm = geometric_map(tt, rasterize(scene, offset, points))
        crops.append(
            tt.collate([(gm, at - offset, -heading_deg, PATCH)])
        )  # (1, 3, 100, 100), as get_node_timestep_data
    assert crops[0].shape == (1, 3, 100, 100) and torch.equal(crops[0], crops[1])
    drivable = crops[0][0, 0].numpy() > 0.5  # (forward, left) pixels

    def px(forward_m: float, left_m: float) -> bool:
        return bool(drivable[round(PATCH[1] + 3 * forward_m), round(PATCH[0] + 3 * left_m)])

    assert px(0, 0) and px(25, 0) and px(-2, 0) and not px(25, 6) and not px(25, -6)
    assert px(15, 10) and not px(15, -10) and not px(5, 10)


def test_int_ee_me_is_int_ee_plus_the_map_keys():
    plain, with_map = hyperparams(), hyperparams(map=True)
    assert plain == HYPERPARAMS and plain["use_map_encoding"] is False
    assert {k for k in plain if plain[k] != with_map[k]} == {"use_map_encoding"} and with_map["use_map_encoding"]
    assert with_map["map_encoder"]["VEHICLE"] == {  # experiments/nuScenes/models/int_ee_me/config.json
        "heading_state_index": 6,
        "patch_size": PATCH,
        "map_channels": len(LAYERS),
        "hidden_channels": [10, 20, 10, 1],
        "output_size": 32,
        "masks": [5, 5, 5, 3],
        "strides": [2, 2, 1, 1],
        "dropout": 0.5,
    }
    assert hyperparams(map=True, batch_size=16)["batch_size"] == 16


@pytest.fixture(scope="module")
def data(tiny_world, tmp_path_factory):
    """Data overrides for the 3-scene tiny world (1 train, 1 val, 1 test scene), its MTPP samples and DataModule."""
    from hydra.utils import instantiate

    from mtpp.baselines.trajectron.shared_samples import compose_data, load_samples

    base = [
        f"paths.data_dir={tmp_path_factory.mktemp('data')}",
        "data=nuscenes",
        f"data.dataroot={tiny_world}",
        "data.process_workers=1",
    ]
    samples = load_samples(base)
    dm = instantiate(compose_data(base).data)
    dm.setup("test")
    return base, samples, dm


@pytest.fixture(scope="module")
def runs(data, tmp_path_factory):
    """A 4-iteration `train --map` run (validation at 2 and 4) and a 2-iteration run without it."""
    from mtpp.baselines.trajectron.run import main

    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("tppmap")
    assert main(["train", "--run-dir", str(root / "map"), "--map", "--max-iters", "4", *TRAIN, *data[0]]) == 0
    argv = ["train", "--run-dir", str(root / "plain"), "--max-iters", "2", "--no-predict", *TRAIN, *data[0]]
    assert main(argv) == 0
    return root / "map", root / "plain"


@needs_tt
def test_train_with_map_trains_and_predicts_exactly_mtpp_test_samples(runs, data):
    from mtpp.baselines.trajectron.external import load_external_predictions
    from mtpp.baselines.trajectron.fit import read_curve
    from mtpp.predictions import sample_keys

    run, plain = runs
    _, _, dm = data
    curve = read_curve(run / "curve.csv")
    assert [r["iteration"] for r in curve] == [2, 4]
    assert all(np.isfinite([r["train_loss"], r["val_nll"], r["val_FDE_6s"]]).all() for r in curve)
    summary = json.loads((run / "trajectron.json").read_text())
    assert summary["map"] == {"layers": list(LAYERS), "px_per_m": PX_PER_M, "patch_px": PATCH}
    assert summary["iterations"] == 4 and json.loads((plain / "trajectron.json").read_text())["map"] is None
    st = torch.load(run / "checkpoints" / "best.pt", weights_only=False)
    st_plain = torch.load(plain / "checkpoints" / "best.pt", weights_only=False)
    assert any("map_encoder" in k for k in st["state_dict"]) and not any(
        "map_encoder" in k for k in st_plain["state_dict"]
    )
    # without --map the hyperparameters are int_ee's as before; with it they differ in use_map_encoding only
    assert st_plain["hyperparams"] == hyperparams(batch_size=16, node_freq_mult_train=False)
    assert {k for k in st["hyperparams"] if st["hyperparams"][k] != st_plain["hyperparams"][k]} == {"use_map_encoding"}
    pred = load_external_predictions(run / "predictions.npz", expected_steps=12)
    keys = list(zip(pred["scene"].tolist(), pred["instance"].tolist(), pred["keyframe"].tolist()))
    assert keys == sample_keys(dm.cache, np.asarray(dm.rows["test"]))
    assert pred["paths"].shape == (len(keys), 1, 12, 2) and np.isfinite(pred["paths"]).all()


@needs_tt
def test_predict_uses_the_runs_map(runs, data, tmp_path, capsys):
    """`predict` of the map run rebuilds its map (the same predictions as training wrote; with the map blanked they
    change), records it, and `--map` on a run without one is one line, exit code 2."""
    from mtpp.baselines.trajectron.dataset import SampleIndex
    from mtpp.baselines.trajectron.external import load_external_predictions
    from mtpp.baselines.trajectron.fit import load_model, most_likely
    from mtpp.baselines.trajectron.run import main

    run, plain = runs
    base, samples, _ = data
    out = tmp_path / "p.npz"
    assert main(["predict", "--run-dir", str(run), "--out", str(out), *base]) == 0
    info = json.loads(out.with_suffix(".json").read_text())
    assert info["map"]["layers"] == list(LAYERS) and info["trained"]["map"]["px_per_m"] == PX_PER_M
    got = load_external_predictions(out, expected_steps=12)["paths"]
    np.testing.assert_array_equal(got, load_external_predictions(run / "predictions.npz", expected_steps=12)["paths"])
    tt = compat.load()
    best = run / "checkpoints" / "best.pt"
    index = SampleIndex(tt, samples, samples.splits["test"], torch.load(best, weights_only=False)["hyperparams"])
    model, _ = load_model(tt, index.env, best)
    np.testing.assert_allclose(most_likely(model, index)[:, None], got, atol=1e-9)
    for scene in index.env.scenes:  # blank the map: the predictions must change
        gm = scene.map["VEHICLE"]
        gm.data[:] = 0
        gm._torch_map = gm._last_padded_map = gm._last_padding = None
    assert np.abs(most_likely(model, index)[:, None] - got).max() > 1e-3
    capsys.readouterr()
    assert main(["predict", "--run-dir", str(plain), "--map", "--out", str(tmp_path / "q.npz"), *base]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "was trained without a map" in err


@needs_tt
def test_a_run_of_the_other_kind_is_refused_in_one_line(runs, data, tmp_path, capsys):
    from mtpp.baselines.trajectron.run import main

    run, plain = runs
    capsys.readouterr()
    assert main(["train", "--run-dir", str(plain), "--resume", "--map", "--max-iters", "4", *TRAIN]) == 2
    assert "that run was trained without --map" in capsys.readouterr().err
    bad = ["train", "--run-dir", str(tmp_path / "x"), "--max-iters", "2", *TRAIN]
    assert main([*bad, "--map", "--init-from", str(plain / "checkpoints" / "best.pt"), *data[0]]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "was trained without --map, this run with it" in err
    assert main([*bad, "--init-from", str(run / "checkpoints" / "best.pt"), *data[0]]) == 2
    assert "was trained with --map, this run without it" in capsys.readouterr().err


@needs_tt
def test_map_predictions_do_not_see_the_future(runs, data):
    """Moving every vehicle after keyframe K (which also widens the raster's extent) leaves the predictions of
    samples at t <= K bit-identical: the map is static and its pixels do not depend on the extent."""
    from mtpp.baselines.trajectron.dataset import SampleIndex
    from mtpp.baselines.trajectron.fit import load_model, most_likely

    run, _ = runs
    _, samples, _ = data
    tt = compat.load()
    split = samples.splits["test"]
    K = int(np.median([k[2] for k in split.keys]))
    edited = copy.deepcopy(samples)
    for scene in edited.scenes.values():
        for tr in scene.tracks.values():
            tr.xy[K + 1 :] = tr.xy[K + 1 :] + np.array([60.0, -40.0])
    best = run / "checkpoints" / "best.pt"
    paths = []
    for s in (samples, edited):
        index = SampleIndex(tt, s, split, torch.load(best, weights_only=False)["hyperparams"])
        model, _ = load_model(tt, index.env, best)
        paths.append(most_likely(model, index))
    past = np.array([k[2] <= K for k in split.keys])
    assert past.any() and (~past).any()
    np.testing.assert_array_equal(paths[0][past], paths[1][past])


@needs_tt
def test_crossval_with_map(data, tmp_path):
    from mtpp.baselines.trajectron.external import load_external_predictions
    from mtpp.baselines.trajectron.run import main

    base, _, dm = data
    assert (
        main(
            [
                "crossval",
                "--run-dir",
                str(tmp_path),
                "--map",
                "--max-iters",
                "1",
                *TRAIN,
                *base,
                "data.split.ratios=[0,0,1]",
            ]
        )
        == 0
    )
    summary = json.loads((tmp_path / "trajectron.json").read_text())
    assert summary["map"]["layers"] == list(LAYERS) and len(summary["folds"]) == 3
    pred = load_external_predictions(tmp_path / "predictions.npz", expected_steps=12)
    assert len(pred["paths"]) == sum(len(dm.rows[k]) for k in ("train", "val", "test"))
