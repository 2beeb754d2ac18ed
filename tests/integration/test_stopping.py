"""The shared stopping rule on real tiny runs (experiment=budget, debug=tiny): a plateau that must stop the run at a
known step, the wall-clock cap, the learning curve against the logged validation metrics, and a resume that goes on
counting the plateau's validations (mtpp.callbacks.PlateauStopping, ValCurve; docs/training-budget.md)."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest
import torch

from mtpp.callbacks import CURVE_TAG, read_val_curve
from mtpp.stages import train

# validate every 2 steps (3 training batches an epoch, so across epochs); a gain must be 99 %: after the first
# validation none is, so the run stops at validation patience + 1 once min_steps allows
RULE = [
    "experiment=budget",
    "trainer.max_epochs=-1",  # debug=tiny's 1 epoch would end it first
    "trainer.val_check_interval=2",
    "callbacks.early_stopping.patience=2",
    "callbacks.early_stopping.min_delta=0.99",
    "callbacks.early_stopping.min_steps=0",
    "test=false",
]


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("stop-data")


def stop(run: Path) -> dict:
    return {k: v for k, v in json.loads((run / "metrics.json").read_text()).items() if k.startswith("stop/")}


def logged_val_fde(run: Path) -> dict[int, float]:
    """optimizer step -> val/FDE_6s as the CSV logger wrote it (Lightning logs a validation inside a training step
    at the count of steps before that one: the validation after step 2 is its row 1)."""
    (metrics,) = run.glob("csv/**/metrics.csv")
    with metrics.open() as f:
        return {int(r["step"]) + 1: float(r["val/FDE_6s"]) for r in csv.DictReader(f) if r.get("val/FDE_6s")}


@pytest.mark.parametrize("min_steps, stopped_at", [(0, 6), (7, 8)])
def test_plateau_stops_at_the_known_step(data_dir, tmp_path, tiny_config, min_steps, stopped_at):
    train(tiny_config(data_dir, tmp_path, *RULE, f"callbacks.early_stopping.min_steps={min_steps}"))
    s = stop(tmp_path)
    assert s["stop/reason"] == "plateau" and s["stop/steps"] == stopped_at
    assert s["stop/validations"] == stopped_at // 2 and s["stop/epochs"] == pytest.approx(stopped_at / 3, abs=1e-3)
    assert (s["stop/patience"], s["stop/min_delta"], s["stop/min_steps"]) == (2, 0.99, min_steps)
    assert s["stop/val_every_steps"] == 2 and s["stop/max_minutes"] == 90.0 and s["stop/device"].startswith("1 x cpu")
    curve = read_val_curve(tmp_path / "val_curve.csv")
    assert [p["step"] for p in curve] == list(range(2, stopped_at + 1, 2))
    logged = logged_val_fde(tmp_path)  # the curve holds the validation metrics the logger got
    assert [p["val_FDE_6s"] for p in curve] == pytest.approx([logged[p["step"]] for p in curve], abs=1e-5)
    minutes = [p["wall_minutes"] for p in curve]
    assert minutes == sorted(minutes) and 0 < minutes[-1] <= s["stop/wall_minutes"] < 1
    best = min(curve, key=lambda p: p["val_FDE_6s"])
    assert (s["stop/best_step"], s["stop/best_val_FDE_6s"]) == (best["step"], best["val_FDE_6s"])
    ckpt = json.loads((tmp_path / "metrics.json").read_text())["ckpt/best"]
    assert torch.load(ckpt, map_location="cpu", weights_only=False)["global_step"] == best["step"]


def tensorboard_curve(folder: Path) -> list[tuple[int, float]]:
    """(step = whole seconds, value) of the CURVE_TAG scalar in the event files under `folder`."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    out = []
    for events in sorted({p.parent for p in folder.rglob("events.out.tfevents.*")}):
        acc = EventAccumulator(str(events))
        acc.Reload()
        if CURVE_TAG in acc.Tags()["scalars"]:
            out += [(e.step, e.value) for e in acc.Scalars(CURVE_TAG)]
    return out


def test_time_cap_stops_the_run(data_dir, tmp_path, tiny_config):
    rule = [*RULE, "callbacks.early_stopping.min_delta=0.0", "callbacks.early_stopping.patience=1000"]
    train(tiny_config(data_dir, tmp_path, *rule, "trainer.max_time=00:00:00:02", "logger=tensorboard"))
    s = stop(tmp_path)
    assert s["stop/reason"] == "time_cap" and s["stop/max_minutes"] == pytest.approx(2 / 60, abs=1e-3)
    assert round(2 / 60, 4) <= s["stop/wall_minutes"] < 1  # minutes to 4 decimals, as the curve
    curve = read_val_curve(tmp_path / "val_curve.csv")
    assert curve[-1]["step"] == s["stop/steps"]  # a last validation where the cap stopped it, as Trajectron++'s
    board = tensorboard_curve(tmp_path)  # the same points, against whole seconds of the same clock
    assert [v for _, v in board] == pytest.approx([p["val_FDE_6s"] for p in curve], abs=1e-5)
    assert all(abs(t - p["wall_minutes"] * 60) <= 1 for (t, _), p in zip(board, curve))


def test_resume_goes_on_counting_the_plateau(data_dir, tmp_path, tiny_config):
    """Stopped by max_steps after validation 2 (one without a gain), the resumed run stops at step 6 as the
    uninterrupted run does (test_plateau_stops_at_the_known_step); a count restarted from zero would stop at 10."""
    first = tiny_config(data_dir, tmp_path, *RULE, "trainer.max_steps=4")
    train(first)
    s1 = stop(tmp_path)
    assert s1["stop/reason"] == "max_steps" and s1["stop/steps"] == 4
    ckpt = torch.load(tmp_path / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=False)
    (state,) = [v for k, v in ckpt["callbacks"].items() if k.startswith("PlateauStopping")]
    assert ckpt["global_step"] == 4 and state["wait_count"] == 1
    train(tiny_config(data_dir, tmp_path, *RULE, "ckpt_path=last"))
    s2 = stop(tmp_path)
    assert s2["stop/reason"] == "plateau" and s2["stop/steps"] == 6
    assert [p["step"] for p in read_val_curve(tmp_path / "val_curve.csv")] == [2, 4, 6]  # each validation once
    assert s2["stop/wall_minutes"] > s1["stop/wall_minutes"]  # the clock goes on from the checkpoint's


def test_a_run_resumed_at_its_cap_stops_at_once(data_dir, tmp_path, tiny_config):
    """The Timer's elapsed time is in last.ckpt: the same trainer.max_time leaves nothing to train."""
    rule = [*RULE, "callbacks.early_stopping.min_delta=0.0", "callbacks.early_stopping.patience=1000"]
    train(tiny_config(data_dir, tmp_path, *rule, "trainer.max_time=00:00:00:02"))
    first = stop(tmp_path)
    train(tiny_config(data_dir, tmp_path, *rule, "trainer.max_time=00:00:00:02", "ckpt_path=last"))
    again = stop(tmp_path)
    assert again["stop/reason"] == "time_cap" and again["stop/steps"] == first["stop/steps"]
    assert again["stop/validations"] == first["stop/validations"]


@pytest.mark.slow
def test_ddp_processes_stop_together_on_the_synced_metric(data_dir, tmp_path):
    """Two CPU processes (gloo): both stop at the same plateau step, rank 0 writes one curve."""
    import os
    import subprocess
    import sys

    root = Path(__file__).resolve().parents[2]
    ddp = ["trainer=ddp", "trainer.accelerator=cpu", "trainer.devices=2", "trainer.precision=32-true"]
    args = ["debug=tiny", "logger=csv", f"paths.data_dir={data_dir}", f"hydra.run.dir={tmp_path}", *ddp, *RULE]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    r = subprocess.run([sys.executable, str(root / "train.py"), *args], capture_output=True, text=True, env=env)
    assert r.returncode == 0, r.stderr[-3000:]
    s = stop(tmp_path)
    assert s["stop/reason"] == "plateau" and s["stop/steps"] == 6 and s["stop/device"].startswith("2 x cpu")
    assert [p["step"] for p in read_val_curve(tmp_path / "val_curve.csv")] == [2, 4, 6]
