"""The checkpoint carries its processing config: the module checks its sizes against it, and eval.py and the
Predictor feed the model data processed that way, refusing (one line) settings that change its inputs; a truncated,
foreign or missing checkpoint, or one whose shapes disagree with the config, ends in one line (fault injection,
tests/faults.py)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import lightning as L
import pytest
import torch
from conftest import TINY_MODEL
from faults import cli_error, error

from mtpp.checkpoints import check_checkpoint, check_state_fits
from mtpp.data.datamodule import MTPPDataModule
from mtpp.data.samples import ProcessConfig
from mtpp.errors import ConfigError, DataError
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


# ---- fault injection (tests/faults.py): broken checkpoints end in one line -------------------------------
@pytest.fixture
def plain_ckpt(tmp_path) -> Path:
    """A checkpoint of the tiny model with the default processing."""
    return save(MTPPModule(**TINY), tmp_path / "model.ckpt")


def test_checkpoint_faults(plain_ckpt, tmp_path):
    from mtpp.eval import load_module

    dm = MTPPDataModule(source={}, process={})
    assert isinstance(load_module(str(plain_ckpt), dm), MTPPModule)  # the good one loads
    cut = tmp_path / "cut.ckpt"
    cut.write_bytes(plain_ckpt.read_bytes()[:1000])
    junk = tmp_path / "junk.ckpt"
    junk.write_text("not a checkpoint")
    cases = {
        "truncated checkpoint": (cut, "cut.ckpt"),
        "not a checkpoint": (junk, "junk.ckpt"),
        "checkpoint path is a folder": (tmp_path, "is a folder"),
        "checkpoint does not exist": (tmp_path / "nope.ckpt", "no such checkpoint"),
    }
    for case, (path, name) in cases.items():
        with pytest.raises((DataError, ConfigError)) as e:
            load_module(str(path), dm)
        error(case, e, name)
    with pytest.raises(ConfigError) as e:
        check_state_fits(check_checkpoint(plain_ckpt), plain_ckpt, MTPPModule(**{**TINY, "d_model": 32, "heads": 4}))
    error("checkpoint whose shapes disagree with the config", e, "model.ckpt", "differ in shape", "d_model")
    trajectron = {"state_dict": {f"VEHICLE/edge_encoder_{i}.weight": torch.zeros(3) for i in range(99)}}
    with pytest.raises(DataError) as e:  # init_from=<a Trajectron++ checkpoint>: not 99 mismatches
        check_state_fits(trajectron, "trajectron.ckpt", MTPPModule(**TINY))
    error("init_from a Trajectron++ checkpoint", e, "trajectron.ckpt", "not an MTPP checkpoint", "none of its 99")


def test_cli_eval_truncated_checkpoint(plain_ckpt, tmp_path, tiny_world):
    cut = tmp_path / "cut.ckpt"
    cut.write_bytes(plain_ckpt.read_bytes()[:1000])
    r = subprocess.run(
        [
            sys.executable,
            "eval.py",
            "data=nuscenes",
            f"data.dataroot={tiny_world}",
            f"paths.data_dir={tmp_path / 'data'}",
            f"hydra.run.dir={tmp_path / 'run'}",
            "data.process_workers=1",
            f"ckpt_path={cut}",
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
    )
    cli_error("eval.py with a truncated checkpoint", r, "cut.ckpt", "not a readable checkpoint")
