"""The ensemble's training cost counts each pre-training once and each fold's own training, not the pre-training
(or the wait for it) that its run/seconds includes."""

from __future__ import annotations

import json

from mtpp.ensemble import cost_seconds, fold_seconds


def test_fold_seconds():
    assert fold_seconds({"run/fit_seconds": 15.0, "run/seconds": 480.0, "pretrain/seconds": 465.0}) == 15.0
    assert fold_seconds({"run/seconds": 480.0, "pretrain/seconds": 465.0}) == 15.0  # made it (or waited for it)
    assert fold_seconds({"run/seconds": 20.0, "pretrain/seconds": 465.0}) == 20.0  # found it cached
    assert fold_seconds({"run/seconds": 30.0}) == 30.0  # no pre-training


def test_cost_counts_each_pretraining_once(tmp_path):
    folds = {}
    for seed in (0, 1):
        for scene, seconds in (("a", 300.0), ("b", 12.0)):
            d = tmp_path / f"s{seed}" / scene
            d.mkdir(parents=True)
            where = "data" if scene == "a" else "/abs/data"  # the folds name one pre-training both ways
            m = {"run/seconds": seconds, "pretrain/seconds": 280.0}
            m["pretrain/ckpt"] = f"{where}/pretrain/key{seed}/checkpoints/best.ckpt"
            (d / "metrics.json").write_text(json.dumps(m))
            folds.setdefault(scene, []).append(d)
    assert cost_seconds(folds) == {"folds": 2 * (20.0 + 12.0), "pretrainings": 560.0, "pretrained_models": 2}
