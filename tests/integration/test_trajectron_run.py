"""Trajectron++ end to end on a tiny world, fast enough for CI (one thread, a few iterations): MTPP's own samples
as its items, training through the CLI (learning curve, checkpoints, resume to identical weights), the predictions
file of exactly MTPP's test samples, its scoring by mtpp.compare, causality of its predictions, and
leave-one-scene-out. Needs the `trajectron` package, which `make install` (and so CI) installs."""

from __future__ import annotations

import copy
import json

import numpy as np
import pytest
import torch

from mtpp.baselines.trajectron import compat
from mtpp.baselines.trajectron.external import load_external_predictions

pytestmark = pytest.mark.skipif(
    not compat.available(), reason="the `trajectron` package is not installed: make install"
)

TRAIN = ["--batch-size", "16", "--val-every", "2", "--threads", "1", "--min-iters", "0"]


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
def run(data, tmp_path_factory):
    """One 4-iteration training run through the CLI (validation at 2 and 4)."""
    from mtpp.baselines.trajectron.run import main

    torch.set_num_threads(1)
    run_dir = tmp_path_factory.mktemp("tpp") / "run"
    assert main(["train", "--run-dir", str(run_dir), "--max-iters", "4", *TRAIN, *data[0]]) == 0
    return run_dir


def test_items_are_mtpp_samples_with_its_inputs_and_targets(data):
    """One item per MTPP sample; the node's history is MTPP's input history and the label MTPP's raw target."""
    from mtpp.baselines.trajectron.config import hyperparams
    from mtpp.baselines.trajectron.dataset import SampleIndex
    from mtpp.data.samples import frame_to_world
    from mtpp.predictions import ground_truth_world, sample_keys

    _, samples, dm = data
    tt = compat.load()
    rows = np.asarray(dm.rows["test"])
    index = SampleIndex(tt, samples, samples.splits["test"], hyperparams())
    assert [it.key for it in index.items] == sample_keys(dm.cache, rows)
    history = frame_to_world(
        dm.cache.arrays["history"][rows], dm.cache.arrays["origin"][rows], dm.cache.arrays["rotation"][rows]
    )  # (N, 5, 2)
    future = ground_truth_world(dm.cache, rows)
    for i, it in enumerate(index.items):
        offset = index.env.scenes[it.scene].offset
        node_hist = it.node.get(np.array([it.t - 4, it.t]), {"position": ["x", "y"]}) + offset
        np.testing.assert_allclose(node_hist, history[i], atol=2e-3)  # the cache stores float32 frame offsets
        np.testing.assert_allclose(it.target + offset, future[i], atol=1e-9)
        el = index.element(i)
        np.testing.assert_allclose(el[2].numpy(), it.target, atol=1e-3)  # label = MTPP's raw target
    mult = SampleIndex(tt, samples, samples.splits["test"], hyperparams(), node_freq_mult=True)
    assert len(mult) >= len(index)  # the official multiplier repeats curvy tracks; off by default


def test_cli_trains_logs_and_predicts_mtpp_test_samples(run, data):
    from mtpp.baselines.trajectron.fit import read_curve
    from mtpp.callbacks import read_val_curve
    from mtpp.predictions import sample_keys

    _, samples, dm = data
    curve = read_curve(run / "curve.csv")
    assert [r["iteration"] for r in curve] == [2, 4]
    assert all(np.isfinite([r["train_loss"], r["val_nll"], r["val_FDE_6s"]]).all() for r in curve)
    assert (run / "checkpoints" / "best.pt").is_file() and (run / "checkpoints" / "last.pt").is_file()
    assert any((run / "tb").iterdir())
    summary = json.loads((run / "trajectron.json").read_text())
    assert summary["iterations"] == 4 and summary["stopped"] == "max_iters" and summary["threads"] == 1
    assert summary["train_samples"] == len(samples.splits["train"]) and summary["choice/target"] == "raw"
    # the learning curve in MTPP's form (val_curve.csv) holds curve.csv's numbers; the budget as metrics.json's
    points = read_val_curve(run / "val_curve.csv")
    assert [(p["step"], p["val_FDE_6s"]) for p in points] == [(r["iteration"], r["val_FDE_6s"]) for r in curve]
    assert [p["wall_minutes"] for p in points] == [round(r["seconds"] / 60, 4) for r in curve]
    best = min(curve, key=lambda r: r["val_nll"])
    assert summary["stop/reason"] == "max_steps" and summary["stop/steps"] == 4 and summary["stop/validations"] == 2
    assert summary["stop/best_step"] == best["iteration"] and summary["stop/best_val_FDE_6s"] == best["val_FDE_6s"]
    assert summary["stop/wall_minutes"] >= points[-1]["wall_minutes"] and summary["stop/val_every_steps"] == 2
    from test_stopping import tensorboard_curve

    board = tensorboard_curve(run / "tb")  # MTPP's TensorBoard curve: the same tag, step = whole seconds
    assert [v for _, v in board] == pytest.approx([p["val_FDE_6s"] for p in points], rel=1e-5)  # curve.csv: 6 digits
    assert len(board) == len(curve) and all(abs(t - r["seconds"]) <= 1 for (t, _), r in zip(board, curve))
    pred = load_external_predictions(run / "predictions.npz", expected_steps=12)
    keys = list(zip(pred["scene"].tolist(), pred["instance"].tolist(), pred["keyframe"].tolist()))
    assert keys == sample_keys(dm.cache, np.asarray(dm.rows["test"]))  # exactly MTPP's test samples
    assert pred["paths"].shape == (len(keys), 1, 12, 2) and np.isfinite(pred["paths"]).all()
    assert np.all(pred["probs"] == 1)


def test_predictions_scored_by_compare_on_common_samples(run, data, tmp_path):
    from hydra import compose, initialize_config_dir

    from mtpp.cli import CONF_DIR
    from mtpp.compare import compare

    base, _, dm = data
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        cfg = compose(
            "compare",
            overrides=[
                *base,
                f"paths.output_dir={tmp_path}",
                "baselines=[cv]",
                f"predictions={{Trajectron++: {run / 'predictions.npz'}}}",
            ],
        )
        res = compare(cfg)
    n = len(dm.rows["test"])
    assert res["Trajectron++"]["test/samples"] == res["CV"]["test/samples"] == n
    assert res["Trajectron++"]["test/coverage"] == 1.0
    assert 0 < res["Trajectron++"]["test/ADE_6s"] < 100 and "test/minADE_3_6s" not in res["Trajectron++"]


def test_resume_ends_with_the_same_weights(run, data, tmp_path):
    from mtpp.baselines.trajectron.run import main

    resumed = tmp_path / "resumed"
    assert main(["train", "--run-dir", str(resumed), "--max-iters", "2", "--no-predict", *TRAIN, *data[0]]) == 0
    assert main(["train", "--run-dir", str(resumed), "--resume", "--max-iters", "4", "--no-predict", *TRAIN]) == 0
    a = torch.load(run / "checkpoints" / "last.pt", weights_only=False)
    b = torch.load(resumed / "checkpoints" / "last.pt", weights_only=False)
    assert a["iteration"] == b["iteration"] == 4
    for k, v in a["state_dict"].items():
        assert torch.equal(v, b["state_dict"][k]), k
    assert (resumed / "curve.csv").read_text().splitlines()[1:] != []
    from mtpp.callbacks import read_val_curve

    steps = [p["step"] for p in read_val_curve(resumed / "val_curve.csv")]
    assert steps == [2, 4]  # the first run's point and the resumed run's, once each
    summary = json.loads((resumed / "trajectron.json").read_text())
    assert summary["stop/wall_minutes"] >= read_val_curve(resumed / "val_curve.csv")[-1]["wall_minutes"]
    assert main(["train", "--run-dir", str(tmp_path / "none"), "--resume", *TRAIN, *data[0]]) == 2


def test_predictions_do_not_see_the_future(run, data):
    """Moving every vehicle after keyframe K leaves the predictions of samples at t <= K unchanged."""
    from mtpp.baselines.trajectron.dataset import SampleIndex
    from mtpp.baselines.trajectron.fit import load_model, most_likely

    _, samples, _ = data
    tt = compat.load()
    split = samples.splits["test"]
    K = int(np.median([k[2] for k in split.keys]))
    edited = copy.deepcopy(samples)
    for scene in edited.scenes.values():
        for tr in scene.tracks.values():
            tr.xy[K + 1 :] = tr.xy[K + 1 :] + np.array([3.0, -2.0])
    paths = []
    for s in (samples, edited):
        index = SampleIndex(
            tt, s, split, torch.load(run / "checkpoints" / "best.pt", weights_only=False)["hyperparams"]
        )
        model, _ = load_model(tt, index.env, run / "checkpoints" / "best.pt")
        paths.append(most_likely(model, index))
    past = np.array([k[2] <= K for k in split.keys])
    assert past.any() and (~past).any()
    np.testing.assert_array_equal(paths[0][past], paths[1][past])
    assert np.abs(paths[0][~past] - paths[1][~past]).max() > 0.5


def test_leave_one_scene_out_predicts_every_sample_once(data, tmp_path):
    from mtpp.baselines.trajectron.run import main
    from mtpp.predictions import sample_keys

    base, _, dm = data
    ov = [*base, "data.split.ratios=[0,0,1]"]
    assert main(["crossval", "--run-dir", str(tmp_path), "--max-iters", "2", *TRAIN, *ov]) == 0
    summary = json.loads((tmp_path / "trajectron.json").read_text())
    assert len(summary["folds"]) == 3 and all(f["iterations"] == 2 for f in summary["folds"])
    assert all(f["test"] not in f["train"] and f["val"] not in f["train"] for f in summary["folds"])
    pred = load_external_predictions(tmp_path / "predictions.npz", expected_steps=12)
    keys = sorted(zip(pred["scene"].tolist(), pred["instance"].tolist(), pred["keyframe"].tolist()))
    every = sorted(sample_keys(dm.cache, np.concatenate([dm.rows[k] for k in ("train", "val", "test")])))
    assert keys == every


def test_zero_iterations_are_refused(tmp_path, capsys):
    """--max-iters 0 would write the predictions of an untrained model: one line, exit code 2, nothing written."""
    from mtpp.baselines.trajectron.run import main

    run_dir = tmp_path / "run"
    assert main(["train", "--run-dir", str(run_dir), "--max-iters", "0", *TRAIN]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "mtpp: error: --max-iters 0 trains nothing" in err and "--max-iters >= 1" in err
    assert not run_dir.exists()


def test_init_from_starts_a_fine_tuning_from_a_checkpoints_weights(run, data, tmp_path, capsys):
    """--init-from (pre-train on the world, fine-tune elsewhere): the model starts with exactly the checkpoint's
    weights (a fresh optimiser and count), the run records where it started, and a file that is not a Trajectron++
    checkpoint is one line naming it, exit code 2."""
    from mtpp.baselines.trajectron.config import hyperparams
    from mtpp.baselines.trajectron.dataset import SampleIndex
    from mtpp.baselines.trajectron.fit import build_model, read_checkpoint, start_from
    from mtpp.baselines.trajectron.run import main

    _, samples, _ = data
    tt = compat.load()
    index = SampleIndex(tt, samples, samples.splits["train"], hyperparams())
    _, registrar = build_model(tt, index.env, index.hp, "cpu")
    best = run / "checkpoints" / "best.pt"
    before = copy.deepcopy(registrar.model_dict.state_dict())
    start_from(registrar, best)
    want = read_checkpoint(best)["state_dict"]
    assert any(not torch.equal(before[k], want[k]) for k in want)  # a fresh model differs from the trained one
    for k, v in registrar.model_dict.state_dict().items():
        assert torch.equal(v, want[k]), k
    tuned = tmp_path / "tuned"
    argv = ["train", "--run-dir", str(tuned), "--max-iters", "2", "--no-predict", *TRAIN, "--init-from", str(best)]
    assert main([*argv, *data[0]]) == 0
    summary = json.loads((tuned / "trajectron.json").read_text())
    assert summary["fit"]["init_from"] == str(best) and summary["iterations"] == 2
    foreign = tmp_path / "mtpp.ckpt"
    torch.save({"state_dict": {}, "hyper_parameters": {}}, foreign)  # a Lightning checkpoint's shape
    capsys.readouterr()
    bad = ["train", "--run-dir", str(tmp_path / "bad"), "--max-iters", "2", *TRAIN, "--init-from", str(foreign)]
    assert main([*bad, *data[0]]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"{foreign}: not a Trajectron++ checkpoint" in err
