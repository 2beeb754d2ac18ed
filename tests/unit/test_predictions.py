"""mtpp.predictions: the sample keys are SampleCache.sample_id, files round-trip and bad ones are one-line
DataErrors naming the file, rows match by key, and the frame -> world conversion inverts the cache's frame."""

from __future__ import annotations

import numpy as np
import pytest

from mtpp.data.datamodule import MTPPDataModule
from mtpp.errors import DataError
from mtpp.predictions import (
    baseline_predictions,
    by_row,
    ground_truth_world,
    load_predictions,
    match_rows,
    predictions_of,
    save_predictions,
    to_world,
)


@pytest.fixture(scope="module")
def cache(tiny_world, tmp_path_factory):
    dm = MTPPDataModule(
        source={"_target_": "mtpp.sources.NuScenesSource", "dataroot": str(tiny_world), "version": "v1.0-trainval"},
        process={"smoothing": "none"},
        cache_dir=str(tmp_path_factory.mktemp("cache")),
        process_workers=1,
    )
    dm.prepare_data()
    dm.setup()
    return dm.cache


def test_keys_world_and_round_trip(cache, tmp_path):
    rows = np.arange(0, len(cache), 7)[:20]
    a = cache.arrays
    world = to_world(cache, rows, np.asarray(a["history"][rows]))  # (N, H+1, 2)
    assert np.abs(world[:, -1] - a["origin"][rows]).max() < 1e-9  # the current point is the frame's origin
    gt = ground_truth_world(cache, rows)
    pred = predictions_of(cache, rows, np.asarray(a["future"][rows])[:, None], frame=True)
    assert [(s, i, k) for s, i, k in zip(pred["scene"], pred["instance"], pred["keyframe"])] == [
        cache.sample_id(r) for r in rows
    ]
    np.testing.assert_allclose(pred["paths"][:, 0], gt, atol=1e-9)
    path = save_predictions(tmp_path / "p.npz", pred)
    back = load_predictions(path)
    assert all(np.array_equal(back[k], pred[k]) for k in pred)
    got = by_row(back, cache, rows[::-1][:5])  # order-free matching by key
    assert sorted(got) == sorted(rows[::-1][:5].tolist())
    np.testing.assert_allclose(got[int(rows[-1])][0][0], gt[-1], atol=1e-9)


def test_bad_files_name_themselves(cache, tmp_path):
    rows = np.arange(4)
    pred = baseline_predictions("cv", cache, rows)
    assert pred["paths"].shape == (4, 1, 12, 2) and (pred["probs"] == 1).all()
    with pytest.raises(DataError, match="nope.npz: predictions file not found"):
        load_predictions(tmp_path / "nope.npz")
    np.savez(tmp_path / "partial.npz", **{k: v for k, v in pred.items() if k != "probs"})
    with pytest.raises(DataError, match=r"partial.npz: predictions file lacks arrays \['probs'\]"):
        load_predictions(tmp_path / "partial.npz")
    good = save_predictions(tmp_path / "good.npz", pred)
    (tmp_path / "cut.npz").write_bytes(good.read_bytes()[:200])
    with pytest.raises(DataError, match="cut.npz: not a readable predictions file"):
        load_predictions(tmp_path / "cut.npz")
    with pytest.raises(DataError, match="shape.npz: expected paths"):
        save_predictions(tmp_path / "shape.npz", {**pred, "paths": pred["paths"][:, 0]})
    twice = {k: np.concatenate([v, v[:1]]) for k, v in pred.items()}
    with pytest.raises(DataError, match="twice.npz: sample .* appears more than once"):
        match_rows(twice, cache, rows, "twice.npz")
