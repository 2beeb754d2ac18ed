"""Pre-training and fine-tuning (issue "Real traffic"): named-scene splits, init_from (weights only, a clear
error on a shape mismatch), the cached pre-training of experiment=real, and the leave-one-scene-out command
whose pooled table is the sample-weighted mean of its folds."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from mtpp.data.split import make_split
from mtpp.errors import ConfigError
from mtpp.fit import init_weights
from mtpp.stages import train

ROOT = Path(__file__).resolve().parents[2]
REAL = ROOT.parent / "shared" / "data" / "nuscenes-mini-scenarionet"
TINY_PRETRAIN = 'pretrain.overrides=["data=synthetic","debug=tiny","test=false","model.lr=1e-3"]'


def test_named_scene_split():
    names = ["a", "b", "c", "d"]
    assert make_split("scenes", names, test=["c"]) == {"train": ["a", "b", "d"], "val": [], "test": ["c"]}
    assert make_split("scenes", names, test=["c"], val=["a"]) == {"train": ["b", "d"], "val": ["a"], "test": ["c"]}
    assert make_split("scenes", names, test=["c"], val="train") == {
        "train": ["a", "b", "d"],
        "val": ["a", "b", "d"],
        "test": ["c"],
    }
    with pytest.raises(ConfigError, match="data.split.test: no scene named 'x'"):
        make_split("scenes", names, test=["x"])
    with pytest.raises(ConfigError, match="share scenes"):
        make_split("scenes", names, test=["a"], val=["a"])


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("finetune-data")


def test_init_from_loads_weights_and_refuses_other_shapes(data_dir, tmp_path, tiny_config):
    train(tiny_config(data_dir, tmp_path / "a", "test=false"))
    ckpt = next((tmp_path / "a" / "checkpoints").glob("epoch*.ckpt"))
    from hydra.utils import instantiate

    model = instantiate(tiny_config(data_dir, tmp_path / "b").model)
    init_weights(model, str(ckpt))
    saved = torch.load(ckpt, map_location="cpu", weights_only=False)["state_dict"]
    assert all(torch.equal(v, saved[k]) for k, v in model.state_dict().items())
    # a fine-tuning-only part (the offsets' per-step factors) may be missing: it starts at 1
    scaled = instantiate(tiny_config(data_dir, tmp_path / "b", "model.prior=cv", "model.offset_scale=true").model)
    init_weights(scaled, str(ckpt))
    assert torch.equal(scaled.net.residual.offset_scale.factor, torch.ones(1, 12))
    assert all(torch.equal(v, saved[k]) for k, v in scaled.state_dict().items() if k in saved)
    wider = instantiate(tiny_config(data_dir, tmp_path / "c", "model.d_model=64").model)
    with pytest.raises(ConfigError, match=r"does not fit the model config: .* differ in shape"):
        init_weights(wider, str(ckpt))
    with pytest.raises(ConfigError, match="init_from=.*no such checkpoint"):
        init_weights(model, str(tmp_path / "missing.ckpt"))
    # through train.py: one line, exit code 2
    r = subprocess.run(
        [
            sys.executable,
            str(ROOT / "train.py"),
            f"paths.data_dir={data_dir}",
            "debug=tiny",
            f"init_from={ckpt}",
            "model.d_model=64",
            f"hydra.run.dir={tmp_path / 'd'}",
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 2 and "does not fit the model config" in r.stderr
    assert len([line for line in r.stderr.splitlines() if line.startswith("mtpp: error")]) == 1


@pytest.mark.skipif(not REAL.is_dir(), reason="the shared real scenes are not here")
def test_experiment_real_pretrains_once_then_fine_tunes(data_dir, tmp_path, tiny_config):
    over = ("experiment=real", f"data.dataroot={REAL}", TINY_PRETRAIN)
    first = train(tiny_config(data_dir, tmp_path / "one", *over))
    first = first or json.loads((tmp_path / "one" / "metrics.json").read_text())
    m1 = json.loads((tmp_path / "one" / "metrics.json").read_text())
    assert m1["pretrain/cached"] is False and Path(m1["pretrain/ckpt"]).is_file() and first is not None
    assert m1["ckpt/init_from"] == m1["pretrain/ckpt"] and Path(m1["ckpt/best"]).is_file()
    assert Path(m1["pretrain/ckpt"]).is_relative_to(data_dir / "pretrain")
    assert m1["data/scenes"] == 5 and m1["data/samples_test"] == 0  # 4 train + 1 val scenes, no test
    train(tiny_config(data_dir, tmp_path / "two", *over))
    m2 = json.loads((tmp_path / "two" / "metrics.json").read_text())
    assert m2["pretrain/cached"] is True and m2["pretrain/ckpt"] == m1["pretrain/ckpt"]
    # the offsets' factors: fitted on the training split before epoch 1 (their values on hand-built offsets are
    # tested in test_residual.py), one row per speed band, then fixed. Known answers through the real callback: the
    # fit moved them from their start (1), and a shrink grid of [0] alone sets every one of them to exactly 0
    from mtpp.models import MTPPModule

    best = MTPPModule.load_from_checkpoint(m1["ckpt/best"], map_location="cpu").net.residual.offset_scale.factor
    assert best.shape == (2, 12) and not torch.equal(best, torch.ones_like(best))  # below and from 8 m/s
    train(tiny_config(data_dir, tmp_path / "zero", *over, "callbacks.offset_scale_fit.shrink=[0.0]"))
    m0 = json.loads((tmp_path / "zero" / "metrics.json").read_text())
    zero = MTPPModule.load_from_checkpoint(m0["ckpt/best"], map_location="cpu").net.residual.offset_scale.factor
    assert torch.equal(zero.detach(), torch.zeros(2, 12)) and m0["pretrain/cached"] is True
    cfg = tiny_config(data_dir, tmp_path / "one", *over)
    # a resumed run keeps its factors fixed: no refit, and the optimiser does not move them either
    last = tmp_path / "one" / "checkpoints" / "last.ckpt"
    before = torch.load(last, map_location="cpu", weights_only=False)["state_dict"]["net.residual.offset_scale.factor"]
    more = f"trainer.max_epochs={int(cfg.trainer.max_epochs) + 1}"
    train(tiny_config(data_dir, tmp_path / "one", *over, f"ckpt_path={last}", more))
    after = torch.load(last, map_location="cpu", weights_only=False)
    assert after["epoch"] == int(cfg.trainer.max_epochs) + 1 and torch.equal(
        after["state_dict"]["net.residual.offset_scale.factor"], before
    )
    with pytest.raises(ConfigError, match=r"model.freeze=\['decoder'\] keeps parts at their starting weights"):
        train(tiny_config(data_dir, tmp_path / "bad", *over[:2], "pretrain=null", "model.freeze=[decoder]"))
    with pytest.raises(ConfigError, match="pretrain.overrides: the pre-training uses this run's model config"):
        train(tiny_config(data_dir, tmp_path / "bad", *over[:2], 'pretrain.overrides=["model.d_model=16"]'))
    with pytest.raises(ConfigError, match=r"the pre-training uses this run's processing and augmentation"):
        train(tiny_config(data_dir, tmp_path / "bad", *over[:2], 'pretrain.overrides=["data.process.frame=heading"]'))


def test_pretraining_cache_follows_the_code_that_trains():
    from mtpp.stages import fingerprint_files

    names = {f"{p.parent.name}/{p.name}" for p in fingerprint_files()}
    assert {
        "models/network.py",
        "data/augment.py",
        "world/traffic.py",
        "mtpp/domain.py",
        "mtpp/fit.py",
    } <= names  # the core
    # the stage runner and the entry point decide nothing the weights learn: editing them keeps the cache
    assert not names & {"mtpp/stages.py", "mtpp/train.py", "report/realism.py", "report/summary.py"}
    assert not names & {"mtpp/crossval.py", "report/readme.py"}


def test_pretraining_takes_the_runs_processing(data_dir, tmp_path, tiny_config):
    from mtpp.stages import pretrain_config, pretrain_key

    over = ("experiment=real", f"data.dataroot={REAL}", TINY_PRETRAIN)
    base = tiny_config(data_dir, tmp_path / "a", *over)
    heading = tiny_config(
        data_dir,
        tmp_path / "b",
        *over,
        "data.process.frame=heading",
        "data.process.history_steps=3",
        "data.rotation=false",
        "data.scale=[0.8,1.5]",
    )
    pre, pre_h = pretrain_config(base), pretrain_config(heading)
    assert pre.data.source._target_.endswith("SyntheticSource")  # the overrides' data, the run's processing
    assert pre.data.process.frame == "translation" and pre_h.data.process.frame == "heading"
    assert pre_h.data.process.history_steps == 3 and pre_h.data.process == heading.data.process
    assert pre.data.rotation is True and list(pre.data.scale) == [0.8, 1.5]  # and the run's augmentation
    assert pre_h.data.rotation is False and list(pre_h.data.scale) == [0.8, 1.5]
    assert pretrain_key(pre) != pretrain_key(pre_h)
    # an optimiser key of the overrides (Hydra's parse, a float) applies to the copied model; shapes stay the run's
    assert pre.model.lr == 1e-3 and base.model.lr == 2e-4 and pre.model.d_model == base.model.d_model
    assert list(pre.model.freeze) == [] and list(base.model.freeze)  # the fine-tuning freezes, the pre-training not
    # the offsets' factors are the fine-tuning's: a run with them shares the pre-training of a run without
    scaled = pretrain_config(tiny_config(data_dir, tmp_path / "c", *over, "model.offset_scale=true"))
    assert scaled.model.offset_scale is False and pretrain_key(scaled) == pretrain_key(pre)


@pytest.mark.skipif(not REAL.is_dir(), reason="the shared real scenes are not here")
def test_crossval_pools_the_folds(data_dir, tmp_path):
    out = tmp_path / "cv"
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "mtpp.crossval",
            "--dataroot",
            str(REAL),
            "--out",
            str(out),
            "--methods",
            "recipe",
            "paper",
            "--extra",
            "debug=tiny",
            "trainer.limit_test_batches=1.0",  # every test sample (the speed report below predicts them all)
            f"paths.data_dir={data_dir}",
            "logger=csv",
            TINY_PRETRAIN,
        ],
        capture_output=True,
        text=True,
        timeout=900,
        cwd=ROOT,
    )
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    summary = json.loads((out / "crossval.json").read_text())
    folds = summary["folds"]["recipe"]
    assert folds == summary["folds"]["paper"] and len(folds) >= 3
    assert not set(folds) & set(summary["scenes_without_samples"])
    metrics = {s: json.loads((out / "recipe" / s / "metrics.json").read_text()) for s in folds}
    n = {s: m["data/samples_test"] for s, m in metrics.items()}
    for key in ("ADE_1s", "FDE_6s"):
        for row, prefix in (("MTPP", "test/"), ("CV", "baseline/cv/test/")):
            pooled = sum(n[s] * metrics[s][prefix + key] for s in folds) / sum(n.values())
            assert summary["methods"]["recipe"][row][key] == pytest.approx(pooled)
    assert summary["methods"]["recipe"]["CV"] == summary["methods"]["paper"]["CV"]  # the same test samples
    assert summary["methods"]["recipe"]["MTPP"]["samples"] == sum(n.values())
    assert "| MTPP (experiment=real) |" in r.stdout and "| CV |" in r.stdout
    # by speed: the tested checkpoints again on the same test samples; all bands pooled = the pooled metrics
    from mtpp.report.speed import fold_rows, speed_table

    rows = np.concatenate([fold_rows(out / "recipe" / s) for s in folds])
    assert len(rows) == sum(n.values())
    assert rows[:, 1].mean() == pytest.approx(summary["methods"]["recipe"]["MTPP"]["FDE_6s"], rel=1e-4)
    assert rows[:, 2].mean() == pytest.approx(summary["methods"]["recipe"]["CV"]["FDE_6s"], rel=1e-4)
    assert f"| all | {len(rows)} | {rows[:, 1].mean():.2f} | {rows[:, 2].mean():.2f} |" in speed_table(rows)
    # the factors of each fold's tested checkpoint: two bands (8 m/s), as saved; none for the paper's model
    from mtpp.report.speed import factor_table, fold_factors

    edges, factor = fold_factors(out / "recipe" / folds[0])
    saved = torch.load(metrics[folds[0]]["ckpt/tested"], map_location="cpu", weights_only=False)
    assert edges == [8.0] and np.array_equal(
        factor, saved["state_dict"]["net.residual.offset_scale.factor"].double().numpy()
    )
    assert fold_factors(out / "paper" / folds[0]) is None
    table = factor_table({folds[0]: (edges, factor)})
    assert (
        f"| {folds[0]} | 0-8 | {factor[0, 1]:.2f} |" in table and f"| {folds[0]} | >= 8 | {factor[1, 1]:.2f} |" in table
    )


def test_every_crossval_method_composes(compose_config, tmp_path):
    """Each method's overrides compose with the real Hydra, and its pre-training (if any) too."""
    from hydra.utils import instantiate

    from mtpp.crossval import LABELS, METHODS
    from mtpp.stages import pretrain_config

    assert set(LABELS) == set(METHODS)
    for name, overrides in METHODS.items():
        cfg = compose_config("train", *overrides, f"data.dataroot={tmp_path}", f"paths.data_dir={tmp_path}")
        assert cfg.data.source._target_.endswith("ScenarioNetSource"), name
        instantiate(cfg.model)  # the model options agree (e.g. offset_scale needs prior=cv)
        if cfg.pretrain is not None:
            pre = pretrain_config(cfg)
            assert pre.data.process == cfg.data.process and pre.data.scale == cfg.data.scale, name
    recipe = compose_config("train", *METHODS["recipe"], f"data.dataroot={tmp_path}")
    assert list(recipe.data.scale) == [0.8, 1.5] and "classifier" not in recipe.model.freeze
    assert "decoder" in recipe.model.freeze and pretrain_config(recipe).model.freeze == []
    assert recipe.model.offset_scale and "offset_scale" not in recipe.model.freeze  # fitted by the fine-tuning
    assert pretrain_config(recipe).model.offset_scale is False
    for name in ("paper", "no-pretrain"):  # trained from scratch: nothing may be frozen
        assert compose_config("train", *METHODS[name], f"data.dataroot={tmp_path}").model.freeze == [], name
    heading = compose_config("train", *METHODS["heading"], f"data.dataroot={tmp_path}")
    assert heading.data.process.frame == "heading" and not heading.data.rotation
    assert list(heading.data.scale) == [0.8, 1.5]  # the recipe's augmentation but for the rotation
