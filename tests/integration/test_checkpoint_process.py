"""The checkpoint carries its processing config: the module checks its sizes against it, and eval.py and the
Predictor feed the model data processed that way, refusing (one line) settings that change its inputs."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import lightning as L
import pytest
import torch
from conftest import TINY_MODEL

from mtpp.data.samples import ProcessConfig
from mtpp.errors import ConfigError
from mtpp.eval import use_checkpoint_process
from mtpp.models import MTPPModule
from mtpp.predictor import Predictor

ROOT = Path(__file__).resolve().parents[2]
TINY = {**TINY_MODEL, "plot_every_n_epochs": 0}
TRAINED = ProcessConfig(frame="heading", on_lane_distance=2.5, raster_size=16, smoothing_kwargs={"process_noise": 3.0})


def save(module: MTPPModule, path: Path) -> Path:
    torch.save(
        {
            "state_dict": module.state_dict(),
            "hyper_parameters": dict(module.hparams),
            "pytorch-lightning_version": L.__version__,
        },
        path,
    )
    return path


@pytest.fixture
def ckpt(tmp_path) -> Path:
    return save(MTPPModule(**TINY, raster_size=16, process=TRAINED.to_dict()), tmp_path / "model.ckpt")


def test_module_sizes_must_equal_its_processing():
    for process, match in [
        ({"future_steps": 8}, "future_steps=12 but data.process.future_steps=8"),
        ({"points_ahead": 9}, "lane_points=18 but data.process.points_ahead=9"),
        ({"raster_size": 32}, "raster_size=64 but data.process.raster_size=32"),
    ]:
        with pytest.raises(ConfigError, match=match):
            MTPPModule(**TINY, map_encoder="map", process=ProcessConfig(**process).to_dict())
    MTPPModule(**TINY, map_encoder="lane", process=ProcessConfig(raster_size=32).to_dict())  # raster unused


def test_predictor_uses_the_checkpoints_processing(ckpt):
    p = Predictor.from_checkpoint(ckpt)
    assert p.cfg == TRAINED
    assert Predictor.from_checkpoint(ckpt, on_lane_distance=4.0).cfg.on_lane_distance == 4.0  # which agents only
    for override in ({"frame": "translation"}, {"smoothing": "none"}, {"min_side_offset": 0.0}):
        with pytest.raises(ConfigError, match=f"trained on data processed with {next(iter(override))}="):
            Predictor.from_checkpoint(ckpt, **override)


def test_predictor_never_replaces_future_steps(tmp_path):
    old = MTPPModule(**TINY)  # a checkpoint without a processing config (older mtpp): the caller's is taken...
    assert old.hparams.process is None
    path = save(old, tmp_path / "old.ckpt")
    assert Predictor.from_checkpoint(path, frame="heading").cfg.frame == "heading"
    with pytest.raises(ConfigError, match="future_steps=12 but data.process.future_steps=8"):  # ...sizes checked
        Predictor.from_checkpoint(path, future_steps=8)


def test_eval_takes_the_checkpoints_processing(ckpt, compose_config):
    cfg = compose_config("eval", f"ckpt_path={ckpt}", "data.process.frame=translation", "data.process.target=smoothed")
    use_checkpoint_process(cfg, torch.load(ckpt, weights_only=False), str(ckpt))  # outside Hydra: all of it
    assert ProcessConfig(**cfg.data.process) == TRAINED


def test_eval_cli_refuses_data_processed_differently(ckpt, tmp_path):
    run = [
        sys.executable,
        "eval.py",
        f"ckpt_path={ckpt}",
        f"hydra.run.dir={tmp_path / 'run'}",
        f"paths.data_dir={tmp_path / 'data'}",
    ]
    r = subprocess.run([*run, "data.process.frame=translation"], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr[-3000:]
    line = [ln for ln in r.stderr.splitlines() if ln.startswith("mtpp: error:")]
    assert len(line) == 1 and "model.ckpt" in line[0] and "frame='heading' (here 'translation')" in line[0], line
