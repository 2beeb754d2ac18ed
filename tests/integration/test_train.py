"""End to end through the real Hydra compose, the real devkit on a tiny synthetic world, and the real Trainer."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from omegaconf import OmegaConf

from mtpp.stages import train

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="session")
def data_dir(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("mtpp-data")


@pytest.mark.parametrize("model", ["none", "map", "lane"])
def test_fast_dev_run_every_model(data_dir, tmp_path, model, tiny_config):
    cfg = tiny_config(
        data_dir,
        tmp_path,
        f"model={model}",
        "decoding=nar",
        "+trainer.fast_dev_run=true",
        "test=false",
        "callbacks.model_checkpoint=null",
    )
    assert train(cfg) == {}
    assert json.loads((tmp_path / "metrics.json").read_text())["data/kept"] > 0


def test_train_writes_metrics_and_checkpoints(data_dir, tmp_path, tiny_config):
    cfg = tiny_config(data_dir, tmp_path, "model=lane", "decoding=ar", "trainer.max_epochs=2")
    metrics = train(cfg)
    for t in range(1, 7):
        # the sum of the 2t step errors up to t s holds the final one: 2t ADE_t - 2(t-1) ADE_(t-1) >= FDE_t > 0
        ade, before = metrics[f"test/ADE_{t}s"], metrics.get(f"test/ADE_{t - 1}s", 0.0)
        assert 2 * t * ade - 2 * (t - 1) * before >= metrics[f"test/FDE_{t}s"] - 1e-3 > 0
        assert metrics[f"baseline/cv/test/FDE_{t}s"] > 0
    assert metrics["test/ADE_6s"] >= metrics["test/ADE_1s"]
    saved = json.loads((tmp_path / "metrics.json").read_text())
    assert saved["test/FDE_6s"] == pytest.approx(metrics["test/FDE_6s"])
    assert (tmp_path / "checkpoints" / "last.ckpt").exists()
    assert list((tmp_path / "checkpoints").glob("epoch*.ckpt"))
    # the checkpoint rebuilds the model exactly
    from mtpp.models.module import MTPPModule

    model = MTPPModule.load_from_checkpoint(tmp_path / "checkpoints" / "last.ckpt", map_location="cpu")
    assert model.hparams.map_encoder == "lane" and model.hparams.decoding == "ar"
    assert model.hparams.process == OmegaConf.to_container(cfg.data.process)  # the checkpoint carries its processing

    # eval.py scores the same checkpoint on the same test split: same numbers as the training run's test
    # when both used the best checkpoint; here compare against a fresh eval of that very checkpoint twice.
    best = next((tmp_path / "checkpoints").glob("epoch*.ckpt"))
    from mtpp.eval import evaluate

    ecfg = tiny_config(data_dir, tmp_path / "eval", f"ckpt_path={best}", config="eval")
    m1 = evaluate(ecfg)
    assert m1["test/FDE_6s"] == pytest.approx(metrics["test/FDE_6s"], rel=1e-5)
    import numpy as np

    pred = np.load(tmp_path / "eval" / "predictions.npz")
    assert pred["paths"].shape[1:] == (3, 12, 2) and np.allclose(pred["probs"].sum(1), 1.0, atol=1e-5)


def test_eval_baseline_cli(data_dir, tmp_path, tiny_config):
    from mtpp.eval import evaluate

    m = evaluate(tiny_config(data_dir, tmp_path, "baseline=cv", config="eval"))
    assert m["test/ADE_1s"] < m["test/ADE_6s"]
    assert (tmp_path / "predictions.npz").exists()


def test_cli_config_error_exits_2(data_dir, tmp_path):
    r = subprocess.run(
        [
            sys.executable,
            str(ROOT / "eval.py"),
            f"paths.data_dir={data_dir}",
            "debug=tiny",
            f"hydra.run.dir={tmp_path}",
        ],
        capture_output=True,
        text=True,
        cwd=tmp_path,
        timeout=300,
    )
    assert r.returncode == 2, r.stderr[-2000:]
    assert "ckpt_path" in r.stderr and "Traceback" not in r.stderr


TINY_WITHOUT_DEBUG = [
    "+world.scenes=6",
    "+world.grid=[4,3]",
    "+world.density=12.0",
    "data.batch_size=32",
    "data.eval_batch_size=64",
    "data.process_workers=1",
    "model.d_model=32",
    "model.encoder_layers=1",
    "model.decoder_layers=1",
    "model.heads=2",
    "model.ff_dim=64",
    "model.fusion_dim=64",
]


@pytest.mark.parametrize("mode", ["fdr", "overfit"])
def test_debug_modes_run(data_dir, tmp_path, mode, compose_config):
    """debug=fdr (recommended to build the cache before a parallel sweep) and debug=overfit, as documented."""
    extra = (
        [
            "trainer.max_epochs=3",
            "trainer.limit_val_batches=1",
            "trainer.limit_test_batches=1",
            "trainer.overfit_batches=1",
        ]
        if mode == "overfit"
        else []
    )
    cfg = compose_config(
        "train",
        f"paths.data_dir={data_dir}",
        f"paths.output_dir={tmp_path}",
        f"debug={mode}",
        "logger=csv",
        *TINY_WITHOUT_DEBUG,
        *extra,
    )
    metrics = train(cfg)
    if mode == "fdr":
        assert metrics == {} and json.loads((tmp_path / "metrics.json").read_text())["data/kept"] > 0
    else:
        assert metrics["test/FDE_6s"] > 0


def test_debug_tracebacks_shows_the_full_traceback(tmp_path):
    base = [
        sys.executable,
        str(ROOT / "train.py"),
        "data=nuscenes",
        f"data.dataroot={tmp_path / 'missing'}",
        f"hydra.run.dir={tmp_path / 'run'}",
    ]
    short = subprocess.run(base, capture_output=True, text=True, timeout=300)
    assert short.returncode == 2 and "Traceback" not in short.stderr and "mtpp: error:" in short.stderr
    full = subprocess.run(base + ["debug_tracebacks=true"], capture_output=True, text=True, timeout=300)
    assert full.returncode != 0 and "Traceback (most recent call last)" in full.stderr
    assert "HYDRA_FULL_ERROR=1 for a complete" not in full.stderr


def test_readme_resume_command_uses_the_runs_own_config(data_dir, tmp_path):
    """The README's `python train.py hydra.run.dir=<run> ckpt_path=last` on a run made with experiment=quick."""
    run = tmp_path / "run"
    common = [sys.executable, str(ROOT / "train.py")]
    first = subprocess.run(
        common
        + [
            "experiment=quick",
            "debug=tiny",
            f"paths.data_dir={data_dir}",
            "logger=csv",
            "trainer.max_epochs=1",
            f"hydra.run.dir={run}",
        ],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert first.returncode == 0, first.stderr[-2000:]
    saved = {f: (run / ".hydra" / f).read_text() for f in ("config.yaml", "overrides.yaml")}
    conflict = subprocess.run(
        common + [f"hydra.run.dir={run}", "ckpt_path=last", "model=none"], capture_output=True, text=True, timeout=300
    )
    assert (
        conflict.returncode == 2
        and conflict.stderr.count("\n") == 1
        and "conflicts with the run's own" in conflict.stderr
    )
    resumed = subprocess.run(
        common + [f"hydra.run.dir={run}", "ckpt_path=last", "trainer.max_epochs=2"],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    assert {f: (run / ".hydra" / f).read_text() for f in saved} == saved  # the run's own files are untouched
    again = (run / ".hydra" / "resume-1" / "overrides.yaml").read_text()
    assert "experiment=quick" in again and "trainer.max_epochs=2" in again
    ckpt = torch.load(run / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=False)
    assert ckpt["epoch"] >= 1 and ckpt["hyper_parameters"]["d_model"] == 32  # debug=tiny's size, kept
