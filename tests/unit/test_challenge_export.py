"""Challenge export: the devkit's own compute_metrics on our exported records gives our minADE/minFDE."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from faults import error, table, write

from mtpp.errors import DataError
from mtpp.export_challenge import load_lookup, main, sample_token_lookup, to_challenge_records
from mtpp.metrics import ADE, MinADE, MinFDE
from mtpp.predictions import ground_truth_world, predictions_of

K = 3


@pytest.fixture(scope="module")
def dm(tiny_datamodule, tmp_path_factory):
    return tiny_datamodule(tmp_path_factory.mktemp("cache"), process={"smoothing": False})


@pytest.fixture(scope="module")
def helper(tiny_world):
    from nuscenes import NuScenes
    from nuscenes.prediction import PredictHelper

    return PredictHelper(NuScenes(version="v1.0-trainval", dataroot=str(tiny_world), verbose=False))


def cv_predictions(dm, rows: np.ndarray) -> dict[str, np.ndarray]:
    """Constant velocity plus two perturbed modes (slower and drifting left), world coordinates."""
    a = dm.cache.arrays
    hist = np.asarray(a["history"][rows], np.float64)  # (N, H, 2) frame
    v = hist[:, -1] - hist[:, -2]  # (N, 2) m per step
    t = np.arange(1, 13, dtype=np.float64)[None, :, None]  # (1, 12, 1)
    cv = hist[:, -1, None] + v[:, None] * t  # (N, 12, 2)
    modes = np.stack([cv, hist[:, -1, None] + 0.8 * v[:, None] * t, cv + np.array([0.0, 0.3]) * t], 1)
    return predictions_of(dm.cache, rows, modes, np.tile([0.5, 0.2, 0.3], (len(rows), 1)), frame=True)  # (N, 3, 12, 2)


def test_compute_metrics_matches_ours(dm, helper):
    from nuscenes.eval.prediction.compute_metrics import compute_metrics
    from nuscenes.eval.prediction.config import PredictionConfig
    from nuscenes.eval.prediction.metrics import MinADEK, MinFDEK, RowMean

    rows = np.concatenate([dm.rows[s] for s in ("train", "val", "test")])[::3]
    pred = cv_predictions(dm, rows)
    records = to_challenge_records(pred, helper)
    assert len(records) == len(rows) > 100
    assert np.asarray(records[0]["prediction"]).shape == (K, 12, 2)
    assert records[0]["probabilities"] == [0.5, 0.3, 0.2]  # most probable first
    # the devkit's ground truth is the raw annotations, as the unsmoothed cache's future
    gt = ground_truth_world(dm.cache, rows)
    for r, g in zip(records[:20], gt[:20]):
        assert np.abs(helper.get_future_for_agent(r["instance"], r["sample"], 6, in_agent_frame=False) - g).max() < 1e-4

    config = PredictionConfig([MinADEK([1, K], [RowMean()]), MinFDEK([1, K], [RowMean()])], seconds=6, frequency=2)
    theirs = compute_metrics(records, helper, config)
    paths, probs, target = (torch.as_tensor(x) for x in (pred["paths"], pred["probs"], gt))
    ours = {}
    for name, m in {"ADE": ADE(12), "minADE": MinADE(12), "minFDE": MinFDE(12)}.items():
        m.update(paths, probs, target)
        ours[name] = float(m.compute())
    ade1, ade_k = theirs["MinADEK"]["RowMean"]
    fde1, fde_k = theirs["MinFDEK"]["RowMean"]
    print(
        f"minADE_{K}: ours {ours['minADE']:.6f} devkit {ade_k:.6f}; minFDE_{K}: ours {ours['minFDE']:.6f} "
        f"devkit {fde_k:.6f}; ADE (top path): ours {ours['ADE']:.6f} devkit minADE_1 {ade1:.6f}"
    )
    assert ade_k == pytest.approx(ours["minADE"], abs=1e-4)
    assert fde_k == pytest.approx(ours["minFDE"], abs=1e-4)
    assert ade1 == pytest.approx(ours["ADE"], abs=1e-4)
    assert ade_k < ade1 and fde_k < fde1  # the perturbed modes matter


def test_lookup_and_json_cli(dm, helper, tiny_world, tmp_path):
    lookup = sample_token_lookup(helper)
    assert lookup == load_lookup(tiny_world)
    first = helper.data.scene[0]
    assert lookup[(first["name"], 0)] == first["first_sample_token"]
    assert len(lookup) == len(helper.data.sample)

    rows = dm.rows["test"][:10]
    pred = cv_predictions(dm, rows)
    np.savez(tmp_path / "predictions.npz", **pred)
    main([str(tmp_path / "predictions.npz"), "--dataroot", str(tiny_world)])
    saved = json.loads((tmp_path / "challenge.json").read_text())
    assert saved == to_challenge_records(pred, lookup)
    assert saved[0]["instance"] == pred["instance"][0]
    assert saved[0]["sample"] == lookup[(pred["scene"][0], int(pred["keyframe"][0]))]


def test_unknown_sample_and_short_paths(dm, helper):
    pred = cv_predictions(dm, dm.rows["test"][:2])
    with pytest.raises(DataError, match="needs 12"):
        to_challenge_records({**pred, "paths": pred["paths"][:, :, :6]}, helper)
    with pytest.raises(DataError, match="no sample for scene"):
        to_challenge_records({**pred, "keyframe": np.array([999, 998])}, helper)


def test_export_refuses_what_the_challenge_cannot_score(dm, helper, tiny_world, tmp_path, capsys):
    """Fault injection: NaN, a duplicate record, a negative probability and an empty file end in one line naming
    the file (through the CLI: exit 2, no submission written); the submission is strict JSON."""
    pred = cv_predictions(dm, dm.rows["test"][:6])
    nan, neg = pred["paths"].copy(), pred["probs"].copy()
    nan[1, 2, 3, 0] = np.nan
    neg[2, 1] = -0.2
    cases = {
        "nan": ({"paths": nan}, ("'paths'", "non-finite", "record 1")),
        "duplicate": ({k: np.concatenate([v, v[:1]]) for k, v in pred.items()}, ("duplicate sample",)),
        "negative": ({"probs": neg}, ("'probs'", "negative", "record 2")),
        "empty": ({k: v[:0] for k, v in pred.items()}, ("empty submission",)),
    }
    for case, (change, names) in cases.items():
        path = tmp_path / f"{case}.npz"
        np.savez(path, **{**pred, **change})
        with pytest.raises(SystemExit) as e:
            main([str(path), "--dataroot", str(tiny_world), "--out", str(tmp_path / f"{case}.json")])
        assert e.value.code == 2 and not (tmp_path / f"{case}.json").exists(), case
        line = capsys.readouterr().err.strip()
        assert line.startswith(f"mtpp: error: {path}") and "\n" not in line and all(n in line for n in names), line
    for case, (change, names) in cases.items():
        with pytest.raises(DataError) as e:
            to_challenge_records({**pred, **change}, helper)
        error(f"export of {case} predictions", e, *names)
    np.savez(tmp_path / "ok.npz", **pred)
    main([str(tmp_path / "ok.npz"), "--dataroot", str(tiny_world)])
    json.loads((tmp_path / "challenge.json").read_text(), parse_constant=lambda c: pytest.fail(f"{c} in JSON"))


def test_scene_names_used_twice_are_refused(world):
    """Two scenes of one name: a prediction's (scene, keyframe) would get either scene's sample token."""
    scenes = table(world, "scene")
    scenes[1]["name"] = scenes[0]["name"]
    write(world, "scene", scenes)
    with pytest.raises(DataError) as e:
        load_lookup(world)
    error("scene name used twice", e, "scene.json", repr(scenes[0]["name"]), "two scenes")
