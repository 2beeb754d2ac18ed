"""Trajectron++ in the reports: Tables 3-4 take a matched comparison and state the training budget read from the
run's trajectron.json; make results' synthetic and real blocks list the Trajectron++ steps and budgets."""

from __future__ import annotations

import json
from pathlib import Path

from mtpp.report import results
from mtpp.report.runs import Comparison
from mtpp.report.tables import RunIndex, render_markdown, table_trajectron
from mtpp.report.trajectron import budget, budget_lines, summary_of

ROW = {
    "iteration": 100,
    "epoch": 1.0,
    "seconds": 60.0,
    "train_loss": 30.0,
    "val_nll": 40.0,
    "val_ADE": 2.0,
    "val_FDE_6s": 5.0,
    "lr": 0.003,
    "kl_weight": 1.0,
}
SUMMARY = {
    "train_samples": 20000,
    "fit": {"batch_size": 128},
    "epochs": 12.8,
    "iterations": 2000,
    "seconds": 2580.0,
    "device": "cpu",
    "threads": 1,
    "stopped": "plateau",
    "best_val_nll": 12.5,
    "best_iteration": 1500,
    "overrides": ["experiment=quick"],
    "first": ROW,
    "last": {**ROW, "iteration": 2000, "train_loss": 9.0, "val_nll": 13.0},
}


def _run(tmp_path: Path) -> Path:
    run = tmp_path / "tpp"
    run.mkdir()
    (run / "trajectron.json").write_text(json.dumps(SUMMARY))
    (run / "predictions.npz").write_bytes(b"")
    return run


def test_budget_sentence_and_lookup(tmp_path):
    run = _run(tmp_path)
    text = budget(SUMMARY)
    for part in (
        "20,000 training samples of `experiment=quick`",
        "batch 128",
        "2,000 iterations",
        "43.0 min",
        "cpu with 1 thread",
        "validation-loss plateau",
        "iteration 1,500",
        "30.00 / val NLL 40.00",
        "9.00 / 13.00",
    ):
        assert part in text, part
    assert summary_of(run / "predictions.npz") == SUMMARY
    (tmp_path / "real.json").write_text(json.dumps({"trained": SUMMARY, "ckpt": "best.pt"}))
    assert budget_lines({"T": str(tmp_path / "real.npz"), "CV": "baseline:cv"}) == [
        f"- **T**: {text} (predicting with best.pt)."
    ]
    loso = {
        "folds": [{"train": ["a", "b", "c"], "stopped": "plateau"}] * 5,
        "iterations": 3000,
        "seconds": 900.0,
        "device": "cpu",
        "threads": 1,
    }
    assert "leave-one-scene-out over 5 scenes" in budget(loso) and "3,000 iterations" in budget(loso)


def test_tables_3_4_state_the_budget(tmp_path):
    run = _run(tmp_path)
    methods = {
        n: {f"test/{m}_{t}s": v * t for m in ("ADE", "FDE") for t in range(1, 7)} | {"test/samples": 42.0}
        for n, v in (("Trajectron++", 0.3), ("MTPP", 0.2), ("CV", 0.4))
    }
    c = Comparison(
        tmp_path / "compare.json",
        "synthetic",
        None,
        "test",
        methods,
        {"Trajectron++": str(run / "predictions.npz"), "MTPP": "m.npz", "CV": "baseline:cv"},
    )
    t = table_trajectron(RunIndex([], {}), [c], "FDE", "table4")
    ours = t.groups[1]
    assert ours.label == "ours (synthetic, 42 matched samples)"
    assert [r.label for r in ours.rows] == ["Trajectron++", "MTPP", "CV"]
    assert ours.rows[1].bold == set(t.columns)  # MTPP best everywhere here
    md = render_markdown([t])
    assert "Training budget of ours (synthetic, 42 matched samples)" in md and "2,000 iterations" in md


def test_make_results_runs_and_reports_trajectron():
    names = [s.name for s in results.STEPS]
    assert names.index("trajectron-synthetic") < names.index("compare-synthetic")
    assert names.index("trajectron-real-loso") < names.index("compare-real")
    step = {s.name: s for s in results.STEPS}
    train = step["trajectron-synthetic"].command()
    assert train.startswith("python -m mtpp.baselines.trajectron train") and "experiment=quick" in train
    assert "hydra.run.dir" not in train  # a plain CLI
    assert "Trajectron++: outputs/results/trajectron-synthetic/predictions.npz" in step["compare-synthetic"].command()
    assert "outputs/results/compare-synthetic" in results.TABLES.command()  # Tables 3-4 see that comparison


def test_equal_budget_rows_state_each_learned_methods_budget(tmp_path):
    """Tables 3-4 with every learned row of the comparison (two Trajectron++, two MTPP): each row by its method's
    name, and the budget line of an MTPP eval.py file read from its training's metrics.json `stop/` facts."""
    run = _run(tmp_path)
    train = tmp_path / "budget-mtpp-cpu"
    (train / "checkpoints").mkdir(parents=True)
    stop = {
        "stop/reason": "plateau",
        "stop/steps": 4200,
        "stop/epochs": 20.4,
        "stop/wall_minutes": 61.25,
        "stop/best_step": 3700,
        "stop/best_val_FDE_6s": 5.123,
        "stop/device": "1 x cpu (x86_64)",
        "stop/max_minutes": 90.0,
    }
    (train / "metrics.json").write_text(json.dumps(stop))
    ev = tmp_path / "eval-budget-mtpp-cpu"
    (ev / ".hydra").mkdir(parents=True)
    (ev / ".hydra" / "config.yaml").write_text(f"ckpt_path: {train / 'checkpoints' / 'epoch019-fde5.123.ckpt'}\n")
    names = ("Trajectron++", "Trajectron++ with a map", "MTPP", "MTPP CPU-sized", "CV")
    methods = {
        n: {f"test/{m}_{t}s": (1 + i / 10) * t for m in ("ADE", "FDE") for t in range(1, 7)} | {"test/samples": 9.0}
        for i, n in enumerate(names)
    }
    sources = {
        "Trajectron++": str(run / "predictions.npz"),
        "MTPP CPU-sized": str(ev / "predictions.npz"),
        "MTPP": "m.npz",
        "CV": "baseline:cv",
    }
    c = Comparison(tmp_path / "compare.json", "synthetic", None, "test", methods, sources)
    t = table_trajectron(RunIndex([], {}), [c], "FDE", "table4")
    ours = t.groups[1]
    assert [r.label for r in ours.rows] == [
        "Trajectron++",
        "Trajectron++ with a map",
        "MTPP",
        "MTPP CPU-sized",
        "CV",
    ]
    assert ours.rows[3].values["FDE_6s"] == methods["MTPP CPU-sized"]["test/FDE_6s"]
    md = render_markdown([t])
    want = (
        "- **MTPP CPU-sized**: 4,200 steps (20.4 epochs), 61.2 min of training on 1 x cpu (x86_64), cap 90 "
        "min, stopped at a val FDE@6s plateau; best val FDE@6s 5.12 at step 3,700."
    )
    assert want in md and "2,000 iterations" in md
