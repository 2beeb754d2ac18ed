"""The sweep configs compose with the real Hydra; tiny real multiruns (basic and joblib launchers) write one
metrics.json per job, and the Slurm launcher composes as documented."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from omegaconf import OmegaConf

from mtpp.report.build import sweep_jobs

ROOT = Path(__file__).resolve().parents[2]
EXPECTED = {
    "ablation": {"model": "none,map,lane", "decoding": "ar"},
    "decoding": {"decoding": "ar,nar", "model": "lane"},
    "alpha": {
        "model.alpha": "0.01,0.03,0.1,0.3,0.5,0.9",
        "model.mse_scale": "1,100",
        "model": "lane",
        "decoding": "ar",
    },
    "augmentation": {"data.rotation": "true,false", "data.turn_upsampling": "1,6", "model": "lane", "decoding": "ar"},
    "upsampling": {"data.turn_upsampling": "1,3,6,12", "data.rotation": "true", "model": "lane", "decoding": "ar"},
}


@pytest.mark.parametrize("name", sorted(EXPECTED))
def test_sweep_config_composes(name, compose_config):
    cfg = compose_config("train", f"sweep={name}", hydra=True)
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
    assert sorted(len(v) for v in sweep_jobs(["alpha"]).values()) == [4] * 12
    assert len(sweep_jobs(["alpha"], ["model.alpha=0.1,0.5", "debug=tiny"])) == 4  # an --extra list replaces the axis


TINY_JOB = (
    "debug=tiny",
    "logger=csv",
    "trainer.limit_train_batches=1",
    "trainer.limit_val_batches=1",
    "trainer.limit_test_batches=1",
    "baseline_rows=[]",
)


def test_table_script_runs_its_sweep_and_rebuilds_the_table(tmp_path):
    """sweeps/table_5.sh, tiny, from another folder: the ablation's 3 jobs write metrics.json under
    multirun/ablation/ there, and reports/tables.md's Table 5 lists the three models."""
    env = {**os.environ, "PY": sys.executable, "OMP_NUM_THREADS": "1"}
    r = subprocess.run(
        [str(ROOT / "sweeps" / "table_5.sh"), *TINY_JOB, f"paths.data_dir={tmp_path / 'data'}"],
        capture_output=True,
        text=True,
        cwd=tmp_path,
        timeout=600,
        env=env,
    )
    assert r.returncode == 0, r.stderr[-3000:]
    runs = sorted((tmp_path / "multirun" / "ablation").glob("*/*/metrics.json"))
    assert [p.parent.name for p in runs] == [
        "0_decoding=ar,model=none",
        "1_decoding=ar,model=map",
        "2_decoding=ar,model=lane",
    ]
    for path, model in zip(runs, ("none", "map", "lane")):
        m = json.loads(path.read_text())
        assert m["choice/model"] == model and m["choice/decoding"] == "ar" and m["choice/sweep"] == "ablation"
        assert m["test/FDE_6s"] > 0
    text = (tmp_path / "reports" / "tables.md").read_text()
    table5 = text[text.index("Table 5") :].split("####")[0]
    for label in ("MTPP (w/o map)", "MTPP (w/ map)", "MTPP (w/ lane)"):  # our row of each model, from 1 run
        assert any(label in line and line.rstrip().endswith("| 1 |") for line in table5.splitlines()), table5


@pytest.mark.parametrize(
    "wrapper,args,want",
    [
        ("joblib.sh", ["3"], ["hydra/launcher=joblib", "hydra.launcher.n_jobs=3"]),
        (
            "slurm.sh",
            [],
            [
                "hydra/launcher=submitit_slurm",
                "hydra.launcher.partition=a100",
                "hydra.launcher.gpus_per_node=1",
                "hydra.launcher.cpus_per_task=8",
                "hydra.launcher.mem_gb=64",
                "hydra.launcher.timeout_min=720",
            ],
        ),
    ],
)
def test_launcher_recipes_pass_their_overrides(wrapper, args, want, tmp_path):
    """A wrapper adds its launcher overrides before the caller's (here to a script that prints its arguments)."""
    echo = tmp_path / "echo.sh"
    echo.write_text('#!/usr/bin/env bash\nprintf "%s\\n" "$@"\n')
    echo.chmod(0o755)
    r = subprocess.run(
        [str(ROOT / "sweeps" / wrapper), *args, str(echo), "seed=1"],
        capture_output=True,
        text=True,
        env={**os.environ, "PARTITION": "a100"},
        timeout=60,
    )
    assert r.returncode == 0, r.stderr
    assert r.stdout.split() == [*want, "seed=1"]


def _has_plugin(module: str) -> bool:
    import importlib.util

    return importlib.util.find_spec(module) is not None


def test_joblib_launcher_runs_two_jobs_in_parallel_and_the_report_picks_both_up(tmp_path):
    """`sweep=alpha hydra/launcher=joblib` with two alpha values (mse_scale 1): two job processes, two metrics.json, and
    the report's alpha table lists both. The plugin comes with the `sweep` extra (`make test` installs it)."""
    assert _has_plugin("hydra_plugins.hydra_joblib_launcher"), (
        "hydra-joblib-launcher is missing: pip install -e '.[dev,sweep]' (make install does)"
    )
    from mtpp.report.build import write_report

    cmd = [
        sys.executable,
        str(ROOT / "train.py"),
        "-m",
        "sweep=alpha",
        "debug=tiny",
        "logger=csv",
        "hydra/launcher=joblib",
        "hydra.launcher.n_jobs=2",
        "model.alpha=0.3,0.7",
        "model.mse_scale=1",
        f"paths.data_dir={tmp_path / 'data'}",
        f"hydra.sweep.dir={tmp_path / 'mr'}",
        "trainer.limit_train_batches=1",
        "trainer.limit_val_batches=1",
        "trainer.limit_test_batches=1",
        "baseline_rows=[]",
    ]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}  # two jobs on a small CI machine: one thread each
    r = subprocess.run(cmd, capture_output=True, text=True, cwd=tmp_path, timeout=600, env=env)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "Joblib.Parallel(n_jobs=2" in r.stdout  # the joblib launcher ran the jobs, not the basic one
    runs = sorted((tmp_path / "mr").glob("*/metrics.json"))
    assert [p.parent.name for p in runs] == [
        "0_decoding=ar,model.alpha=0.3,model.mse_scale=1,model=lane",
        "1_decoding=ar,model.alpha=0.7,model.mse_scale=1,model=lane",
    ]
    for path, alpha in zip(runs, (0.3, 0.7)):
        m = json.loads(path.read_text())
        assert m["choice/sweep"] == "alpha" and m["test/FDE_6s"] > 0
        assert OmegaConf.load(path.parent / ".hydra" / "config.yaml").model.alpha == alpha
    md, _ = write_report([tmp_path / "mr"], tmp_path / "report")
    text = md.read_text()
    alpha_table = text[text.index("Loss weight alpha") :]
    assert "alpha = 0.3" in alpha_table and "alpha = 0.7" in alpha_table


@pytest.mark.skipif(
    not _has_plugin("hydra_plugins.hydra_submitit_launcher"),
    reason="hydra-submitit-launcher is not installed (pip install -e '.[sweep]')",
)
def test_submitit_slurm_launcher_composes_as_documented():
    """sweeps/README's Slurm command, composition only (`--cfg hydra`): no cluster in CI."""
    overrides = [
        "sweep=ablation",
        "data=nuscenes",
        "data.dataroot=/data/nuscenes",
        "trainer=gpu",
        "hydra/launcher=submitit_slurm",
        "hydra.launcher.partition=gpu",
        "hydra.launcher.gpus_per_node=1",
        "hydra.launcher.cpus_per_task=8",
        "hydra.launcher.mem_gb=64",
        "hydra.launcher.timeout_min=720",
    ]
    r = subprocess.run(
        [sys.executable, str(ROOT / "train.py"), *overrides, "--cfg", "hydra"],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=120,
    )
    assert r.returncode == 0, r.stderr[-3000:]
    launcher = OmegaConf.to_container(OmegaConf.create(r.stdout).hydra.launcher, resolve=False)
    assert launcher["_target_"].endswith("submitit_launcher.SlurmLauncher")
    assert [launcher[k] for k in ("partition", "gpus_per_node", "cpus_per_task", "mem_gb", "timeout_min")] == [
        "gpu",
        1,
        8,
        64,
        720,
    ]
    assert launcher["submitit_folder"] == "${hydra.sweep.dir}/.submitit/%j"  # Slurm logs beside the sweep's jobs


@pytest.mark.slow
def test_report_runs_the_alpha_sweep_with_two_seeds_and_tables_their_spread(tmp_path, tiny_world):
    """`python -m mtpp.report --run-missing --sweeps alpha --seeds 0 1` with a 2-alpha grid on the tiny world:
    4 tiny runs, then the alpha table has 2 seeds per row, mean ± spread and the always-middle row; a second
    dry run finds nothing missing."""
    runs, out = tmp_path / "runs", tmp_path / "rep"
    extra = [
        *TINY_JOB,
        "data=nuscenes",
        f"data.dataroot={tiny_world}",
        f"paths.data_dir={tmp_path / 'data'}",
        "model.alpha=0.1,0.5",  # replaces the alpha axis of the grid
        "model.mse_scale=1",
    ]
    cmd = [sys.executable, "-m", "mtpp.report", str(runs), "--run-missing", "--sweeps", "alpha", "--seeds", "0", "1"]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    r = subprocess.run(
        [*cmd, "--out", str(out), "--extra", *extra], capture_output=True, text=True, timeout=900, env=env
    )
    assert r.returncode == 0, r.stderr[-3000:]
    assert "4 missing job(s) (2 seeds)" in r.stdout
    seeds = sorted(OmegaConf.load(p.parent / ".hydra" / "config.yaml").seed for p in runs.rglob("metrics.json"))
    assert seeds == [0, 0, 1, 1]
    md = (out / "tables.md").read_text()
    part = md.split("## Alpha:", 1)[1].split("\n## ", 1)[0]
    rows = {
        c[1]: c for c in ([x.strip() for x in l.strip("|").split("|")] for l in part.splitlines() if l.startswith("| "))
    }
    for label in ("alpha = 0.1, mse_scale = 1", "alpha = 0.5, mse_scale = 1"):
        assert rows[label][-2:] == ["2", "2"], rows[label]  # seeds, runs
        assert all(" ± " in c for c in rows[label][2:-2]), rows[label]  # every metric: mean ± spread
    middle = rows["always middle"]
    assert middle[2:6] == ["–"] * 4 and 0 < float(middle[6].strip("*")) <= 1  # lane acc (bold if best)
    r = subprocess.run([*cmd, "--dry-run", "--extra", *extra], capture_output=True, text=True, timeout=300, env=env)
    assert r.returncode == 0 and "nothing missing" in r.stdout, r.stdout + r.stderr[-2000:]
