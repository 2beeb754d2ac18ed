"""compare.py: matching by (scene, instance, keyframe), scoring on the common samples, the Hydra entry point."""

from __future__ import annotations

import json

import numpy as np
import pytest
from faults import error

from mtpp.baselines.evaluate import evaluate_baseline
from mtpp.compare import compare, comparison_table, score_predictions
from mtpp.data.samples import frame_to_world
from mtpp.errors import DataError
from mtpp.predictions import baseline_predictions, ground_truth_world, predictions_of, save_predictions


@pytest.fixture(scope="module")
def dm(tiny_datamodule, tmp_path_factory):
    return tiny_datamodule(tmp_path_factory.mktemp("cache"), process={"smoothing": False}, eval_batch_size=64)


def as_predictions(dm, rows, paths, probs=None) -> dict[str, np.ndarray]:
    return predictions_of(dm.cache, rows, paths, probs)


def test_frame_to_world_inverts_processing(dm):
    rows = dm.rows["test"][:5]
    a = dm.cache.arrays
    world = frame_to_world(a["history"][rows], a["origin"][rows], a["rotation"][rows])  # (5, H, 2)
    assert np.abs(world[:, -1] - a["origin"][rows]).max() < 1e-9  # current point = origin
    gt = ground_truth_world(dm.cache, rows)
    assert gt.shape == (5, 12, 2) and gt.dtype == np.float64


def test_baseline_matches_evaluate_baseline(dm):
    cv = baseline_predictions("cv", dm.cache, dm.rows["test"])
    assert cv["paths"].shape == (len(dm.rows["test"]), 1, 12, 2)
    res = score_predictions(dm, "test", {"CV": cv})["CV"]
    ref = evaluate_baseline("cv", dm.eval_dataloader("test"), prefix="test/")
    for t in range(1, 7):
        assert res[f"test/ADE_{t}s"] == pytest.approx(ref[f"test/ADE_{t}s"], abs=1e-4)
        assert res[f"test/FDE_{t}s"] == pytest.approx(ref[f"test/FDE_{t}s"], abs=1e-4)
    assert not any("min" in k for k in res)  # single path: no minADE
    assert res["test/samples"] == res["test/matched"] == len(dm.rows["test"]) and res["test/coverage"] == 1.0
    assert 0.0 <= res["test/offroad_rate_6s"] < 0.5 and res["test/offroad_excluded"] == 0


def test_scores_only_the_common_samples(dm):
    test, train = dm.rows["test"], dm.rows["train"]
    half = test[::2]
    gt = ground_truth_world(dm.cache, half)[:, None]  # (n, 1, 12, 2)
    perm = np.random.default_rng(0).permutation(len(half))
    # the perfect file covers half the test split (shuffled) plus some training rows, which are ignored
    extra = train[:7]
    perfect = as_predictions(
        dm, np.r_[half[perm], extra], np.concatenate([gt[perm], ground_truth_world(dm.cache, extra)[:, None]])
    )
    cv = baseline_predictions("cv", dm.cache, dm.rows["test"])
    res = score_predictions(dm, "test", {"CV": cv, "perfect": perfect})
    assert res["perfect"]["test/ADE_6s"] < 1e-5 and res["perfect"]["test/FDE_6s"] < 1e-5
    assert res["perfect"]["test/offroad_rate_6s"] == 0.0  # raw annotations stay on the road here
    assert res["perfect"]["test/samples"] == res["CV"]["test/samples"] == len(half)
    assert res["perfect"]["test/matched"] == len(half) and res["CV"]["test/matched"] == len(test)
    assert res["perfect"]["test/coverage"] == pytest.approx(len(half) / len(test))
    only = score_predictions(dm, "test", {"CV": as_predictions(dm, half, cv["paths"][::2])})["CV"]
    for k in ("test/ADE_3s", "test/FDE_6s", "test/offroad_rate_6s"):
        assert res["CV"][k] == pytest.approx(only[k], abs=1e-6)

    table = comparison_table(res, "test/")
    assert table.count("\n") == 3 and "| perfect | 0.00 |" in table and "off-road %" in table


def test_multimodal_uses_top3_by_probability(dm):
    rows = dm.rows["test"]
    gt = ground_truth_world(dm.cache, rows)  # (n, 12, 2)
    offsets = np.array([4.0, 3.0, 2.0, 1.0, 0.0])  # m; the exact mode is the least probable
    paths = gt[:, None] + offsets[None, :, None, None] * np.array([1.0, 0.0])  # (n, 5, 12, 2)
    probs = np.tile([0.1, 0.3, 0.25, 0.2, 0.15], (len(rows), 1))
    res = score_predictions(dm, "test", {"M": as_predictions(dm, rows, paths, probs)})["M"]
    assert res["test/ADE_6s"] == pytest.approx(3.0, abs=1e-4)  # most probable = the 3 m offset
    assert res["test/minADE_3_6s"] == pytest.approx(1.0, abs=1e-4)  # top 3 = 3, 2, 1 m offsets
    assert res["test/minFDE_3_1s"] == pytest.approx(1.0, abs=1e-4)


def test_zero_probability_paths_do_not_exist(dm):
    rows = dm.rows["test"]
    gt = ground_truth_world(dm.cache, rows)  # (n, 12, 2)
    offsets = np.array([2.0, 1.0, 0.0])  # m; the exact path has probability 0 (a padded lane)
    paths = gt[:, None] + offsets[None, :, None, None] * np.array([1.0, 0.0])  # (n, 3, 12, 2)
    probs = np.tile([0.6, 0.4, 0.0], (len(rows), 1))  # 2 real paths, fewer than TOP_K = 3
    res = score_predictions(dm, "test", {"M": as_predictions(dm, rows, paths, probs)})["M"]
    assert res["test/ADE_6s"] == pytest.approx(2.0, abs=1e-4)  # most probable = the 2 m offset
    assert res["test/minADE_3_6s"] == pytest.approx(1.0, abs=1e-4)  # min over the 2 real paths, not 0
    assert res["test/minFDE_3_1s"] == pytest.approx(1.0, abs=1e-4)
    # the same paths with the exact one made real (tiny probability) would win the min
    real = score_predictions(dm, "test", {"M": as_predictions(dm, rows, paths, probs + [0, 0, 1e-3])})["M"]
    assert real["test/minADE_3_6s"] < 1e-4
    # a method's sample without any real path cannot be scored
    probs[3] = 0.0
    with pytest.raises(DataError, match="no path with probability > 0"):
        score_predictions(dm, "test", {"M": as_predictions(dm, rows, paths, probs)})


def test_evaluate_baseline_has_no_min_keys(dm):
    ref = evaluate_baseline("cv", dm.eval_dataloader("test"), prefix="test/")
    assert set(ref) == {f"test/{m}_{t}s" for m in ("ADE", "FDE") for t in range(1, 7)}


def test_errors(dm):
    rows = dm.rows["test"][:4]
    gt = ground_truth_world(dm.cache, rows)[:, None]
    with pytest.raises(DataError, match="duplicate sample"):
        score_predictions(dm, "test", {"dup": {k: np.r_[v, v[:1]] for k, v in as_predictions(dm, rows, gt).items()}})
    train_only = as_predictions(dm, dm.rows["train"][:4], ground_truth_world(dm.cache, dm.rows["train"][:4])[:, None])
    with pytest.raises(DataError, match="no test sample"):
        score_predictions(dm, "test", {"a": train_only})
    with pytest.raises(DataError, match="expected .paths."):
        score_predictions(dm, "test", {"a": {**train_only, "probs": np.ones((4, 2))}})


def _no_nan(name: str):
    raise AssertionError(f"compare.json holds {name}, which is not JSON")


def test_short_paths_have_no_long_horizon_columns(dm):
    """A 6-step file (3 s at 2 Hz) is scored up to 3 s: its off-road rate is over 3 s, and it has no 6 s one."""
    rows = dm.rows["test"]
    cv = baseline_predictions("cv", dm.cache, rows)
    short = {**cv, "paths": cv["paths"][:, :, :6]}
    res = score_predictions(dm, "test", {"CV": cv, "short": short})
    assert res["short"]["test/horizon_s"] == 3.0 and res["CV"]["test/horizon_s"] == 6.0
    assert "test/offroad_rate_3s" in res["short"] and "test/offroad_rate_6s" not in res["short"]
    assert "test/ADE_6s" not in res["short"] and res["short"]["test/ADE_3s"] == pytest.approx(res["CV"]["test/ADE_3s"])
    assert res["short"]["test/offroad_rate_3s"] == pytest.approx(res["CV"]["test/offroad_rate_3s"])
    row = next(line for line in comparison_table(res).splitlines() if line.startswith("| short |"))
    assert row.split(" | ")[-3] == "–"  # the off-road % 6s column


def test_non_finite_paths_are_refused_not_scored(dm, tmp_path, compose_config, tiny_world):
    """Fault injection: a NaN path in a file (or a dict) is one line naming the file and the record, before any
    row of compare.json is written."""
    cv = baseline_predictions("cv", dm.cache, dm.rows["test"])
    cv["paths"][4, 0, 11, 0] = np.inf
    with pytest.raises(DataError) as e:
        score_predictions(dm, "test", {"inf": cv})
    error("inf in a predictions dict", e, "inf:", "'paths'", "non-finite", "record 4")
    np.savez(tmp_path / "inf.npz", **cv)
    cfg = compose_config(
        "compare",
        f"paths.data_dir={tmp_path / 'data'}",
        f"paths.output_dir={tmp_path / 'run'}",
        "data=nuscenes",
        f"data.dataroot={tiny_world}",
        f"predictions={{M: {tmp_path / 'inf.npz'}}}",
    )
    with pytest.raises(DataError) as e:
        compare(cfg)
    error("inf in a predictions file", e, "inf.npz", "'paths'", "non-finite", "record 4")
    assert not (tmp_path / "run" / "compare.json").exists()


def test_hydra_entry_point(tiny_world, tmp_path, compose_config):
    from hydra.utils import instantiate

    out = tmp_path / "run"
    pred_file = tmp_path / "mtpp.npz"
    base = [
        f"paths.data_dir={tmp_path / 'data'}",
        "data=nuscenes",
        f"data.dataroot={tiny_world}",
        "data.process_workers=1",
        "data.process.smoothing=false",
    ]
    cfg = compose_config("compare", *base, f"paths.output_dir={tmp_path / 'first'}", "baselines=[cv]")
    compare(cfg)  # builds the cache; now write a predictions file with the CV paths
    first = json.loads((tmp_path / "first" / "compare.json").read_text())
    ref_dm_rows = first["samples_in_split"]
    dm = instantiate(cfg.data)
    dm.setup()
    save_predictions(pred_file, baseline_predictions("cv", dm.cache, dm.rows["test"]))
    cfg = compose_config(
        "compare",
        *base,
        f"paths.output_dir={out}",
        "baselines=[cv,kalman]",
        f"predictions={{MTPP: {pred_file}, Trajectron++: {pred_file}}}",
    )
    res = compare(cfg)
    assert list(res) == ["CV", "KALMAN", "MTPP", "Trajectron++"]
    assert res["MTPP"]["test/ADE_6s"] == pytest.approx(res["CV"]["test/ADE_6s"], abs=1e-6)
    saved = json.loads((out / "compare.json").read_text(), parse_constant=_no_nan)  # strict JSON
    assert saved["methods"]["KALMAN"]["test/FDE_6s"] == pytest.approx(res["KALMAN"]["test/FDE_6s"])
    assert saved["samples_in_split"] == ref_dm_rows == res["CV"]["test/samples"]
    assert (out / "compare.md").read_text().strip() == saved["table"]
    assert saved["sources"]["MTPP"] == str(pred_file)
