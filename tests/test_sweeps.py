"""The sweep configs compose with the real Hydra, and one tiny real multirun writes one metrics.json per job."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from mtpp.cli import CONF_DIR
from mtpp.report.build import sweep_jobs

ROOT = Path(__file__).resolve().parents[1]
EXPECTED = {
    "ablation": {"model": "none,map,lane", "decoding": "ar"},
    "decoding": {"decoding": "ar,nar", "model": "lane"},
    "alpha": {"model.alpha": "0.1,0.3,0.5,0.7,0.9", "model": "lane", "decoding": "ar"},
    "augmentation": {"data.rotation": "true,false", "data.turn_upsampling": "1,6", "model": "lane", "decoding": "ar"},
    "upsampling": {"data.turn_upsampling": "1,3,6,12", "data.rotation": "true", "model": "lane", "decoding": "ar"},
}


@pytest.mark.parametrize("name", sorted(EXPECTED))
def test_sweep_config_composes(name):
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        cfg = compose("train", overrides=[f"+sweep={name}"], return_hydra_config=True)
    params = {k: str(v).replace(" ", "") for k, v in OmegaConf.to_container(cfg.hydra.sweeper.params).items()}
    assert params == EXPECTED[name]
    assert cfg.hydra.sweep.dir.startswith(f"multirun/{name}/")
    assert "paths.data_dir" in cfg.hydra.job.config.override_dirname.exclude_keys
    assert "sweep" not in cfg  # the sweep files only configure Hydra
    assert cfg.model.alpha == 0.5 and cfg.data.turn_upsampling == 6  # nothing else changes


def test_sweep_jobs_expand_the_grid():
    assert len(sweep_jobs(["augmentation"])) == 4
    jobs = sweep_jobs(["ablation", "decoding"])
    assert len(jobs) == 4  # lane/ar is shared
    assert sorted(len(v) for v in sweep_jobs(["alpha"]).values()) == [3] * 5


def test_tiny_multirun_writes_metrics(tmp_path):
    cmd = [sys.executable, str(ROOT / "train.py"), "-m", "+sweep=ablation", "debug=tiny", "logger=csv",
           f"paths.data_dir={tmp_path / 'data'}", f"hydra.sweep.dir={tmp_path / 'mr'}", "trainer.limit_train_batches=1",
           "trainer.limit_val_batches=1", "trainer.limit_test_batches=1", "baseline_rows=[]"]
    r = subprocess.run(cmd, capture_output=True, text=True, cwd=tmp_path, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    runs = sorted((tmp_path / "mr").glob("*/metrics.json"))
    assert [p.parent.name for p in runs] == ["0_decoding=ar,model=none", "1_decoding=ar,model=map",
                                              "2_decoding=ar,model=lane"]
    for path, model in zip(runs, ("none", "map", "lane")):
        m = json.loads(path.read_text())
        assert m["choice/model"] == model and m["choice/decoding"] == "ar" and m["choice/sweep"] == "ablation"
        assert m["test/FDE_6s"] > 0
