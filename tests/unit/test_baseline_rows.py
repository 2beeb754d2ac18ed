"""train.py's baseline rows are scored on exactly the test batches MTPP saw (limit_test_batches included)."""

from __future__ import annotations

import itertools
from types import SimpleNamespace

import pytest
from omegaconf import OmegaConf

from mtpp.baselines.evaluate import evaluate_baseline
from mtpp.fit import baseline_metrics


@pytest.fixture(scope="module")
def dm(tiny_datamodule, tmp_path_factory):
    return tiny_datamodule(tmp_path_factory.mktemp("cache"), eval_batch_size=16)


def test_baselines_follow_the_batches_mtpp_saw(dm):
    assert len(dm.test_dataloader()) >= 2
    cfg = OmegaConf.create({"baseline_rows": ["cv"]})
    one = baseline_metrics(cfg, dm, SimpleNamespace(num_test_batches=[1], world_size=1))
    every = baseline_metrics(cfg, dm, SimpleNamespace(num_test_batches=[float("inf")], world_size=1))
    first = evaluate_baseline("cv", itertools.islice(dm.test_dataloader(), 1))
    full = evaluate_baseline("cv", dm.test_dataloader())
    assert one["baseline/cv/test/FDE_6s"] == pytest.approx(first["test/FDE_6s"])
    assert every["baseline/cv/test/FDE_6s"] == pytest.approx(full["test/FDE_6s"])
    assert first["test/FDE_6s"] != pytest.approx(full["test/FDE_6s"])  # the subset really differs
