"""Data parallelism on the CPU: 2 processes (Lightning's DDP over gloo) train, test and resume through train.py;
their test metrics equal a 1-process evaluation of the same checkpoint, on the same samples. And one training step
under bf16-mixed precision, the GPU default's choice, to show that the model's ops support it."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[2]
DDP = ["trainer=ddp", "trainer.accelerator=cpu", "trainer.devices=2", "trainer.precision=32-true"]
WHOLE = ["trainer.limit_val_batches=null", "trainer.limit_test_batches=null"]  # every sample, on both sides


def cli(script: str, *args: str, timeout: int = 600) -> subprocess.CompletedProcess:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    return subprocess.run(
        [sys.executable, str(ROOT / script), *args], capture_output=True, text=True, timeout=timeout, env=env
    )


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("ddp-data")


@pytest.fixture(scope="module")
def ddp_run(data, tmp_path_factory) -> tuple[Path, Path]:
    """(data_dir, run folder) of a 2-process training of one epoch on the debug=tiny world."""
    run = tmp_path_factory.mktemp("ddp") / "run"
    r = cli("train.py", "debug=tiny", "logger=csv", f"paths.data_dir={data}", f"hydra.run.dir={run}", *DDP, *WHOLE)
    assert r.returncode == 0, r.stderr[-3000:]
    return data, run


def test_ddp_tests_every_sample_once_and_matches_one_process(ddp_run, tmp_path):
    data, run = ddp_run
    metrics = json.loads((run / "metrics.json").read_text())
    assert metrics["test/samples"] == metrics["data/samples_test"] > 2  # not padded, not one rank's share
    r = cli(
        "eval.py",
        f"ckpt_path={metrics['ckpt/tested']}",
        "debug=tiny",
        f"paths.data_dir={data}",
        f"hydra.run.dir={tmp_path / 'eval'}",
        *WHOLE,
    )
    assert r.returncode == 0, r.stderr[-3000:]
    one = json.loads((tmp_path / "eval" / "metrics.json").read_text())
    keys = [k for k in one if k.startswith("test/")]
    assert {"test/FDE_6s", "test/ADE_1s", "test/lane_acc", "test/minFDE_3_6s", "test/loss"} <= set(keys)
    assert {"test/lane_bacc", "test/lane_recall_side", "test/lane_labels_1"} <= set(keys)
    assert sum(metrics[f"test/lane_labels_{k}"] for k in range(3)) == metrics["data/samples_test"]  # every sample
    for k in keys:
        assert metrics[k] == pytest.approx(one[k], rel=1e-6, abs=1e-6), k
    # the physics baseline row is scored on every sample too: it equals eval.py's CV on the same split
    r = cli("eval.py", "baseline=cv", "debug=tiny", f"paths.data_dir={data}", f"hydra.run.dir={tmp_path / 'cv'}")
    cv = json.loads((tmp_path / "cv" / "metrics.json").read_text())
    assert metrics["baseline/cv/test/FDE_6s"] == pytest.approx(cv["test/FDE_6s"], rel=1e-6)
    assert (run / "train_ddp_process_1.log").exists() and not list(run.glob("**/metrics.json"))[1:]


def test_ddp_resumes_on_both_processes(ddp_run):
    _, run = ddp_run
    before = torch.load(run / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=False)
    r = cli("train.py", f"hydra.run.dir={run}", "ckpt_path=last", "trainer.max_epochs=2")
    assert r.returncode == 0, r.stderr[-3000:]
    ckpt = torch.load(run / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=False)
    assert ckpt["epoch"] == before["epoch"] + 1 and ckpt["global_step"] > before["global_step"]  # one more epoch
    loader = ckpt["loops"]["fit_loop"]["state_dict"]["combined_loader"][0]
    assert loader["world"] == 2  # the shuffle's state is a 2-process one
    assert len(ckpt["MTPPDataModule"]["torch_rng_states"]) == 2  # each process's dropout stream
    assert not (run / ".hydra" / "resume-2").exists()  # the child process wrote no Hydra files of its own
    metrics = json.loads((run / "metrics.json").read_text())
    assert metrics["test/samples"] == metrics["data/samples_test"]


def test_eval_refuses_more_than_one_process(ddp_run, tmp_path):
    data, run = ddp_run
    ckpt = json.loads((run / "metrics.json").read_text())["ckpt/tested"]
    r = cli("eval.py", f"ckpt_path={ckpt}", "debug=tiny", f"paths.data_dir={data}", f"hydra.run.dir={tmp_path}", *DDP)
    last = r.stderr.strip().splitlines()[-1]
    assert r.returncode == 2 and last.startswith("mtpp: error: eval scores in one process")
    assert "Traceback" not in r.stderr


def test_one_training_step_in_bf16_mixed_precision(data, tmp_path, tiny_config):
    from mtpp.stages import train

    cfg = tiny_config(
        data,
        tmp_path / "run",
        "trainer.precision=bf16-mixed",
        "trainer.max_steps=1",
        "test=false",
        "callbacks.model_checkpoint=null",
    )
    assert train(cfg) == {}
    ckpt = torch.load(tmp_path / "run" / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=False)
    assert ckpt["global_step"] == 1
    assert all(torch.isfinite(v).all() for v in ckpt["state_dict"].values() if v.is_floating_point())


def test_gpu_configs_ask_for_bf16_and_refuse_it_where_the_gpu_lacks_it(compose_config):
    from mtpp.config_checks import precision_problem

    for group in ("gpu", "ddp"):
        assert compose_config("train", f"trainer={group}").trainer.precision == "bf16-mixed"
    assert compose_config("train").trainer.precision == "32-true"  # the CPU default
    assert compose_config("train", "trainer=ddp").trainer.use_distributed_sampler is False
    assert precision_problem("bf16-mixed", "gpu", cuda=True, bf16=True) is None
    assert precision_problem("bf16-mixed", "auto", cuda=False, bf16=False) is None  # auto falls back to the CPU
    assert "16-mixed or 32-true" in precision_problem("bf16-mixed", "auto", cuda=True, bf16=False)
    assert precision_problem("16-mixed", "gpu", cuda=True, bf16=False) is None
