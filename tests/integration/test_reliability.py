"""Interruption and integrity: a SIGKILLed cache build is never taken as complete, builds are byte-identical,
a non-finite loss stops training naming the samples and keeps the last good checkpoint, and a killed training
run resumes from last.ckpt."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import lightning as L
import numpy as np
import pytest
import torch
from conftest import TINY_MODEL as CONFTEST_TINY_MODEL
from faults import cli_error

from mtpp.callbacks import FiniteLossGuard
from mtpp.data.cache import MARKER, is_complete
from mtpp.data.datamodule import MTPPDataModule
from mtpp.data.samples import ARRAY_FIELDS
from mtpp.errors import TrainingError
from mtpp.models.module import MTPPModule

ROOT = Path(__file__).resolve().parents[2]
HERE = Path(__file__).resolve().parent
TINY_MODEL = {**CONFTEST_TINY_MODEL, "plot_every_n_epochs": 0}


def source(root: Path) -> dict:
    return {"_target_": "mtpp.sources.NuScenesSource", "dataroot": str(root), "version": "v1.0-trainval"}


def datamodule(root: Path, cache_dir: Path, **kw) -> MTPPDataModule:
    return MTPPDataModule(source=source(root), cache_dir=str(cache_dir), process_workers=1, **kw)


def cache_bytes(folder: Path) -> dict[str, bytes]:
    return {f.name: f.read_bytes() for f in sorted(folder.iterdir()) if f.suffix in (".npy", ".json")}


@pytest.fixture(scope="module")
def reference_cache(tiny_world, tmp_path_factory) -> Path:
    """An uninterrupted build of the tiny world."""
    dm = datamodule(tiny_world, tmp_path_factory.mktemp("cache-a"))
    dm.prepare_data()
    return dm.cache_folder


# ---- cache integrity ------------------------------------------------------------------------------------
def test_sigkill_during_preprocessing_leaves_nothing_complete(tiny_world, tmp_path, reference_cache):
    cache_dir = tmp_path / "cache"
    # a deterministic kill: the build SIGKILLs itself right after writing its second array into the temporary
    # folder (the middle of the write, where an interrupted build must not be taken as complete)
    script = textwrap.dedent(f"""
        import os, signal
        from mtpp.data import cache
        from mtpp.data.datamodule import MTPPDataModule
        finish, written = cache._RowStream.finish, []
        def finish_then_die(self):
            finish(self)
            written.append(self.path)
            if len(written) == 2:
                os.kill(os.getpid(), signal.SIGKILL)
        cache._RowStream.finish = finish_then_die
        MTPPDataModule(source={source(tiny_world)!r}, cache_dir={str(cache_dir)!r}, process_workers=1).prepare_data()
    """)
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, timeout=300)
    assert proc.returncode == -signal.SIGKILL, proc.stderr.decode()[-2000:]
    folder = cache_dir / reference_cache.name
    assert not is_complete(folder) and not (folder / MARKER).exists()  # nothing taken as complete
    leftovers = list(cache_dir.glob(".tmp-*"))
    assert leftovers and not any(is_complete(p) for p in leftovers)

    dm = datamodule(tiny_world, cache_dir)
    assert dm.cache_folder == folder
    dm.prepare_data()  # rebuilds
    assert is_complete(folder)
    assert cache_bytes(folder) == cache_bytes(reference_cache)


def test_incomplete_cache_folder_is_rebuilt(tiny_world, tmp_path, reference_cache):
    """A folder under the final name without the marker (e.g. a copy cut short) is never read."""
    folder = tmp_path / "cache" / reference_cache.name
    folder.mkdir(parents=True)
    np.save(folder / "history.npy", np.zeros((3, 5, 2), np.float32))
    dm = datamodule(tiny_world, tmp_path / "cache")
    dm.prepare_data()
    assert is_complete(folder) and cache_bytes(folder) == cache_bytes(reference_cache)


def test_same_seed_and_config_give_identical_cache(tiny_world, tmp_path, reference_cache):
    dm = datamodule(tiny_world, tmp_path / "cache-b")
    dm.prepare_data()
    assert dm.cache_folder.name == reference_cache.name  # same key
    a, b = cache_bytes(reference_cache), cache_bytes(dm.cache_folder)
    assert set(a) >= {f"{k}.npy" for k in ARRAY_FIELDS} | {"meta.json", "report.json"}
    assert [k for k in a if a[k] != b.get(k)] == []  # byte-identical arrays, meta and report


# ---- non-finite loss --------------------------------------------------------------------------------------
NAN_STEP = 3  # the 4th optimizer step sees a NaN


class NaNInputAt(MTPPModule):
    """MTPPModule whose batch at global_step == NAN_STEP carries a NaN history (its own check raises)."""

    def training_step(self, batch, batch_idx):
        if self.global_step == NAN_STEP:
            batch.features = batch.features * float("nan")
        return super().training_step(batch, batch_idx)


class NaNLossAt(MTPPModule):
    """A module without its own check: it returns a NaN loss at global_step == NAN_STEP."""

    def training_step(self, batch, batch_idx):
        loss = super().training_step(batch, batch_idx)
        return loss * float("nan") if self.global_step == NAN_STEP else loss


@pytest.mark.parametrize("module_cls", [NaNInputAt, NaNLossAt], ids=["module-raises", "guard-raises"])
def test_nonfinite_loss_stops_naming_samples_and_keeps_checkpoint(tiny_world, tmp_path, reference_cache, module_cls):
    L.seed_everything(0)
    dm = datamodule(tiny_world, reference_cache.parent, batch_size=8, rotation=False)
    ckpt = L.pytorch.callbacks.ModelCheckpoint(dirpath=tmp_path / "ckpt", save_last=True, every_n_train_steps=1)
    trainer = L.Trainer(
        accelerator="cpu",
        max_steps=10,
        limit_val_batches=0,
        logger=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        callbacks=[FiniteLossGuard(), ckpt],
    )
    with pytest.raises(TrainingError) as e:
        trainer.fit(module_cls(**TINY_MODEL), datamodule=dm)
    msg = str(e.value)
    assert "non-finite" in msg and "\n" not in msg
    rows = [int(r) for r in msg.split("sample index [", 1)[1].split("]", 1)[0].split(",")]
    assert len(rows) == 5
    scene, instance, keyframe = dm.cache.sample_id(rows[0])
    assert f"('{scene}', '{instance}', {keyframe})" in msg  # (scene, instance, keyframe) of the first row
    last = tmp_path / "ckpt" / "last.ckpt"
    assert last.exists()
    state = torch.load(last, map_location="cpu", weights_only=False)
    assert state["global_step"] == NAN_STEP  # written after the last good step, not after the bad one
    model = MTPPModule.load_from_checkpoint(last, map_location="cpu")
    assert all(torch.isfinite(p).all() for p in model.parameters())


# ---- resume a killed training run ----------------------------------------------------------------------
def train_cmd(run_dir: Path, data_dir: Path, *extra: str) -> list[str]:
    return [
        sys.executable,
        "train.py",
        "debug=tiny",
        "logger=csv",
        f"paths.data_dir={data_dir}",
        f"hydra.run.dir={run_dir}",
        "seed=7",
        "trainer.deterministic=true",
        "trainer.limit_train_batches=8",
        "trainer.max_epochs=2",
        "callbacks.last_checkpoint.every_n_train_steps=2",
        "baseline_rows=[]",
        *extra,
    ]


@pytest.mark.slow
def test_killed_training_resumes_from_last_ckpt(tmp_path):
    """Uninterrupted run A vs run B SIGKILLed mid-epoch after its first step checkpoint inside epoch 1, resumed with
    ckpt_path=last. Same seed and deterministic mode: the resumable training loader (mtpp.data.sampler) continues
    with the batches and rotation angles A had, so the final weights and their test metrics match A's."""
    data_dir = tmp_path / "data"
    a = subprocess.run(train_cmd(tmp_path / "A", data_dir), cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert a.returncode == 0, a.stderr[-3000:]

    run_b = tmp_path / "B"
    # killed by its own callback (tests/integration/kill_at_step.py) as step 11 starts: last.ckpt then holds step
    # 10, inside epoch 1 (8 steps per epoch; last.ckpt is refreshed every 2 steps)
    kill = ["+callbacks.kill._target_=kill_at_step.KillAtStep", "+callbacks.kill.step=10"]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(HERE), os.environ.get("PYTHONPATH")]))}
    proc = subprocess.run(train_cmd(run_b, data_dir, *kill), cwd=ROOT, env=env, capture_output=True, timeout=600)
    assert proc.returncode == -signal.SIGKILL, proc.stderr.decode()[-3000:]
    last = run_b / "checkpoints" / "last.ckpt"
    step = torch.load(last, map_location="cpu", weights_only=False)["global_step"]
    assert step == 10, step  # killed inside epoch 1 (8 steps per epoch), after its step-10 checkpoint
    assert not (run_b / "metrics.json").exists()

    b = subprocess.run(
        train_cmd(run_b, data_dir, "ckpt_path=last", "callbacks.kill=null"),  # the resume keeps its overrides
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert b.returncode == 0, b.stderr[-3000:]
    # Compare the final weights and the test metrics of those final weights, not only metrics.json: train.py tests
    # the "best" checkpoint, and a deferred step checkpoint scored with the stale val/FDE_6s of epoch 0 (the step-10
    # one, written before the kill) can be that best on both sides, which makes equal metrics.json meaningless.
    final = [
        torch.load(r / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=False)
        for r in (tmp_path / "A", run_b)
    ]
    assert final[0]["global_step"] == final[1]["global_step"] == 16
    wa, wb = (f["state_dict"] for f in final)
    assert wa.keys() == wb.keys()
    weight_diff = max((wa[k].double() - wb[k].double()).abs().max().item() for k in wa)
    assert weight_diff <= 1e-6, f"after resuming at step {step} the final weights differ by up to {weight_diff:.2e}"

    ma, mb = (fresh_test_metrics(r) for r in (tmp_path / "A", run_b))
    keys = [k for k in ma if k.startswith("test/")]
    assert keys and all(math.isfinite(ma[k]) and math.isfinite(mb[k]) for k in keys)
    diff = {k: (ma[k], mb[k]) for k in keys if not math.isclose(ma[k], mb[k], rel_tol=1e-6, abs_tol=1e-9)}
    assert not diff, f"resumed run differs from the uninterrupted one in {len(diff)}/{len(keys)} metrics: {diff}"
    ja = json.loads((tmp_path / "A" / "metrics.json").read_text())
    jb = json.loads((run_b / "metrics.json").read_text())
    assert ja.keys() == jb.keys() and all(  # wall-clock times aside (run B resumed: it ran a part of the run)
        math.isclose(ja[k], jb[k], rel_tol=1e-6, abs_tol=1e-9)
        for k in ja
        if isinstance(ja[k], float) and not k.endswith("/seconds")
    )


def fresh_test_metrics(run_dir: Path) -> dict[str, float]:
    """Test metrics of the run's final weights (last.ckpt), on the run's own data config."""
    from hydra.utils import instantiate
    from omegaconf import OmegaConf

    cfg = OmegaConf.load(run_dir / ".hydra" / "config.yaml")
    OmegaConf.update(cfg, "paths.output_dir", str(run_dir))
    dm = instantiate(cfg.data)
    model = MTPPModule.load_from_checkpoint(run_dir / "checkpoints" / "last.ckpt", map_location="cpu")
    trainer = L.Trainer(
        accelerator="cpu", logger=False, enable_progress_bar=False, enable_model_summary=False, deterministic=True
    )
    return {k: float(v) for k, v in trainer.test(model, datamodule=dm, verbose=False)[0].items()}


# ---- runs that stay what their label says (resume, run folders) -----------------------------------------
@pytest.fixture(scope="module")
def finished_run(tiny_world, tmp_path_factory) -> dict:
    """A finished one-epoch run of the tiny world (a private copy, to replace), started with a quoted
    hydra.run.dir (a comma and a space in its name, as Hydra needs them quoted)."""
    import shutil

    base = tmp_path_factory.mktemp("runs")
    world = Path(shutil.copytree(tiny_world, base / "world"))
    run = base / "run, 1"
    argv = [
        "debug=tiny",
        "logger=csv",
        f"paths.data_dir={base / 'data'}",
        "data=nuscenes",
        f"data.dataroot={world}",
        "seed=7",
        "baseline_rows=[]",
    ]
    r = train_py(f'hydra.run.dir="{run}"', *argv)
    assert r.returncode == 0, r.stderr[-3000:]
    return {"run": run, "world": world, "base": base}


def train_py(*argv: str, env: dict | None = None) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "train.py", *argv], cwd=ROOT, capture_output=True, text=True, timeout=600, env=env
    )


def test_resume_parses_a_quoted_run_dir_and_keeps_config_group_choices(finished_run, capsys):
    """Hydra's parser reads the resume's command line: a quoted hydra.run.dir is the run's folder, whose saved
    overrides are merged (seed=7 kept, seed=8 a conflict); a config-group choice the run was not made with
    (experiment=quick: null in the run) is a conflict too, not an added key that relabels metrics.json."""
    from mtpp.resume import resume_argv

    run = finished_run["run"]
    argv = [f'hydra.run.dir="{run}"', "ckpt_path=last"]
    merged = resume_argv(argv)
    assert "seed=7" in merged and f"data.dataroot={finished_run['world']}" in merged
    assert merged[-1].startswith("hydra.output_subdir=.hydra/resume-")
    for extra, theirs in (("seed=8", "seed=7"), ("experiment=quick", "experiment=null"), ("model=none", "model=lane")):
        with pytest.raises(SystemExit) as e:
            resume_argv([*argv, extra])
        assert e.value.code == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and f"mtpp: error: {extra} conflicts with the run's own {theirs}" in err
    ddp = [*merged, f'hydra.run.dir="{run}"', "hydra.job.name=train_ddp_process_1", "hydra.output_subdir=null"]
    assert resume_argv(ddp) == ddp  # a DDP child's command line was merged by its rank-0 process


def test_a_run_folder_takes_one_training(finished_run, monkeypatch, capsys):
    """A second training into a folder that holds a run is refused before Hydra writes into it; a folder another
    process writes into is refused naming that process (also to a resume), but not to Lightning's DDP child
    processes, which work in their rank-0 process's folder."""
    from mtpp.resume import claim_run_dir

    run = finished_run["run"]
    saved = (run / ".hydra" / "config.yaml").read_bytes()
    r = train_py("debug=tiny", f'hydra.run.dir="{run}"', "seed=2")
    cli_error("a second training into a run folder", r, f"hydra.run.dir={run} holds a run already", "ckpt_path=last")
    assert (run / ".hydra" / "config.yaml").read_bytes() == saved

    hold = (
        "import sys, time; from mtpp.rundir import lock; lock(sys.argv[1]); print('held', flush=True); time.sleep(600)"
    )
    other = subprocess.Popen([sys.executable, "-c", hold, str(run)], stdout=subprocess.PIPE, text=True)
    try:
        assert other.stdout.readline().strip() == "held"
        r = train_py(f'hydra.run.dir="{run}"', "ckpt_path=last")
        cli_error("a resume while another process trains", r, f"{run} is in use by another run (pid {other.pid})")
        argv = [f'hydra.run.dir="{run}"', "ckpt_path=last"]
        with pytest.raises(SystemExit):
            claim_run_dir(argv)
        assert f"(pid {other.pid})" in capsys.readouterr().err
        claim_run_dir([*argv, "hydra.job.name=train_ddp_process_1", "hydra.output_subdir=null"])  # no error
        monkeypatch.setenv("LOCAL_RANK", "1")
        claim_run_dir(argv)  # no error
    finally:
        other.kill()
        other.wait()


def test_resume_of_a_moved_run_tests_its_own_checkpoints_and_adds_its_time(finished_run):
    """last.ckpt names the best checkpoint by the path it was written at; a resume of the moved folder resolves it
    inside the folder, and metrics.json's run/seconds is the training's time plus the resume's."""
    run = finished_run["run"]
    before = json.loads((run / "metrics.json").read_text())
    moved = run.parent / "moved"
    run.rename(moved)
    try:
        r = train_py(f"hydra.run.dir={moved}", "ckpt_path=last")
        assert r.returncode == 0, r.stderr[-3000:]
        after = json.loads((moved / "metrics.json").read_text())
    finally:
        moved.rename(run)
    for key in ("ckpt/best", "ckpt/tested"):
        assert Path(before[key]).parent == run / "checkpoints"
        assert after[key] == str(moved / "checkpoints" / Path(before[key]).name), key
    assert after["test/FDE_6s"] == pytest.approx(before["test/FDE_6s"], rel=1e-6)  # the same checkpoint, tested
    assert before["run/seconds"] < after["run/seconds"] < before["run/seconds"] + 120


def test_resume_on_other_data_is_refused(finished_run, tiny_world):
    """The checkpoint names the data it was trained on; the run's dataroot replaced by another world, a resume is
    refused naming both (metrics.json untouched)."""
    import shutil

    from conftest import TINY_WORLD

    from mtpp.world import ensure_world

    run, world = finished_run["run"], finished_run["world"]
    trained = torch.load(run / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=False)["mtpp_data"]
    assert trained["samples"]["train"] > 0
    metrics = (run / "metrics.json").read_bytes()
    other = ensure_world(finished_run["base"] / "other", **{**TINY_WORLD, "seed": 2})
    shutil.rmtree(world)
    shutil.copytree(other, world)
    try:
        r = train_py(f'hydra.run.dir="{run}"', "ckpt_path=last")
    finally:
        shutil.rmtree(world)
        shutil.copytree(tiny_world, world)
    cli_error(
        "a resume on other data",
        r,
        "last.ckpt: the checkpoint was trained on data " + trained["digest"],
        f"cache {trained['cache']}",
        "this run has data",
        "a resume continues on the same data",
    )
    assert (run / "metrics.json").read_bytes() == metrics


# ---- crossval folds ----------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def two_scenes(tmp_path_factory) -> Path:
    """A ScenarioNet folder of two 20 s scenes (one car on a straight road), for two leave-one-scene-out folds."""
    from faults import scenarionet_dir

    return scenarionet_dir(tmp_path_factory.mktemp("two-scenes"), 2, name="scene")


def crossval(scenes: Path, out: Path, *extra: str, **kw):
    argv = [sys.executable, "-m", "mtpp.crossval", "--dataroot", str(scenes), "--out", str(out), "--methods", "paper"]
    argv += ["--extra", "debug=tiny", "logger=csv", f"paths.data_dir={out.parent / 'data'}", *extra]
    if kw.get("background"):
        return subprocess.Popen(argv, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return subprocess.run(argv, cwd=ROOT, capture_output=True, text=True, timeout=600)


def test_crossval_folds_die_with_it_and_one_crossval_per_out(two_scenes, tmp_path):
    """A crossval SIGKILLed while a fold trains takes the fold's train.py with it; while it runs, a second
    crossval into the same --out is refused naming it."""
    import time

    from mtpp.rundir import holder

    out = tmp_path / "cv"
    first = crossval(two_scenes, out, "trainer.max_epochs=100000", background=True)  # a fold that never ends
    try:
        deadline, child = time.monotonic() + 300, None
        while child is None and time.monotonic() < deadline and first.poll() is None:
            time.sleep(0.5)
            child = next((holder(f) for f in out.glob("paper/*") if holder(f)), None)
        assert child is not None and child != first.pid, "no fold started training"
        r = crossval(two_scenes, out)
        cli_error("a second crossval into the same --out", r, f"--out {out} is in use by another run (pid {first.pid})")
    finally:
        first.kill()
        first.wait()
    deadline = time.monotonic() + 30
    while Path(f"/proc/{child}").exists() and time.monotonic() < deadline:
        if Path(f"/proc/{child}/stat").read_text().split(")")[-1].split()[0] == "Z":
            break  # dead, waiting for init to reap it
        time.sleep(0.2)
    else:
        assert not Path(f"/proc/{child}").exists(), f"the fold's train.py (pid {child}) outlived its crossval"


@pytest.mark.slow
def test_crossval_reuses_only_folds_of_the_same_config(two_scenes, tmp_path):
    """Finished folds are reused by the same command (nothing retrained) and refused to another, naming the key;
    a killed fold's folder is trained afresh (tests/unit/test_crossval_methods.py compares the configs in a
    second)."""
    out = tmp_path / "cv"
    killed = out / "paper" / "scene-0"
    (killed / "checkpoints").mkdir(parents=True)  # a fold killed before its metrics.json
    r = crossval(two_scenes, out)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-3000:]
    assert r.stdout.count("+ python train.py --multirun") == 1 and (killed / "metrics.json").is_file()
    summary = (out / "crossval.json").read_text()
    again = crossval(two_scenes, out)
    assert again.returncode == 0 and "+ python" not in again.stdout, again.stderr[-3000:]
    changed = crossval(two_scenes, out, "model.d_model=16")
    cli_error(
        "a crossval rerun with other settings",
        changed,
        f"fold paper/scene-0 in {killed} was trained with another config (model.d_model: 32, now 16)",
        "--rerun",
    )
    assert (out / "crossval.json").read_text() == summary
