"""mtpp.predictions: the sample keys are SampleCache.sample_id, files round-trip and bad ones are one-line
DataErrors naming the file, rows match by key, and the frame -> world conversion inverts the cache's frame."""

from __future__ import annotations

import numpy as np
import pytest
from faults import error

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
    with pytest.raises(DataError, match="shape.npz: expected 'paths'"):
        save_predictions(tmp_path / "shape.npz", {**pred, "paths": pred["paths"][:, 0]})
    twice = {k: np.concatenate([v, v[:1]]) for k, v in pred.items()}
    with pytest.raises(DataError, match="twice.npz: sample .* appears more than once"):
        match_rows(twice, cache, rows, "twice.npz")


def _bad_files(pred: dict) -> dict:
    """case -> (one fault of a valid predictions dict, the names its error must hold)."""
    n = len(pred["paths"])
    nan, neg, zero = pred["paths"].copy(), pred["probs"].copy(), pred["probs"].copy()
    nan[2, 0, 5, 1] = np.nan
    neg[1, 0] = -0.5
    zero[3] = 0.0
    inf_probs = pred["probs"].copy()
    inf_probs[0, 0] = np.inf
    return {
        "NaN in paths": ({"paths": nan}, ("'paths'", "non-finite", "record 2")),
        "inf in probs": ({"probs": inf_probs}, ("'probs'", "non-finite", "record 0")),
        "negative probability": ({"probs": neg}, ("'probs'", "negative", "record 1")),
        "probabilities summing to 0": ({"probs": zero}, ("record 3", "no path with probability > 0")),
        "duplicate sample key": (
            {k: np.concatenate([pred[k], pred[k][:1]]) for k in pred},
            ("duplicate sample", f"records 0 and {n}"),
        ),
        "fractional keyframes": ({"keyframe": pred["keyframe"] + 0.5}, ("'keyframe'", "integers", "float64")),
        "float16 world paths": ({"paths": pred["paths"].astype(np.float16)}, ("'paths'", "float16", "float64")),
        "integer world paths": ({"paths": pred["paths"].round().astype(np.int64)}, ("'paths'", "int64", "1 m")),
        "paths 1 s apart (dt)": ({"dt": np.asarray(1.0)}, ("'dt'", "[1.0] s per step", "resample")),
    }


def test_every_fault_of_a_predictions_file_is_one_line(cache, tmp_path):
    """Fault injection: each case breaks one thing of a valid file; load_predictions (compare, the figures and the
    challenge export read files through it) answers one line naming the file, the key and the record."""
    pred = baseline_predictions("cv", cache, np.arange(0, 40, 5))
    assert float(np.abs(pred["paths"]).max()) > 100  # world coordinates, where float16 keeps 0.06 m or less
    for case, (change, names) in _bad_files(pred).items():
        path = tmp_path / f"{case.split()[0]}.npz"
        np.savez(path, **{**pred, **change})
        with pytest.raises(DataError) as e:
            load_predictions(path)
        error(case, e, path.name, *names)
    ok = {**pred, "paths": pred["paths"].astype(np.float32)}  # float32 keeps < 1 mm at these coordinates
    np.savez(tmp_path / "f32.npz", **ok)
    assert load_predictions(tmp_path / "f32.npz")["paths"].dtype == np.float32
    saved = np.load(save_predictions(tmp_path / "saved.npz", pred))
    assert float(saved["dt"]) == 0.5  # the file states its step, so T steps are T * 0.5 s


def test_trajectron_import_uses_the_same_check(cache, tmp_path):
    from mtpp.baselines.trajectron.external import load_external_predictions

    pred = baseline_predictions("cv", cache, np.arange(0, 40, 5))
    for case, (change, names) in _bad_files(pred).items():
        path = tmp_path / f"{case.split()[0]}.npz"
        np.savez(path, **{**pred, **change})
        with pytest.raises(DataError) as e:
            load_external_predictions(path)
        error(f"imported {case}", e, path.name, *names)
