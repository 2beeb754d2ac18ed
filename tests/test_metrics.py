"""Displacement metrics and lane accuracy against a naive Python loop, accumulated over batches."""
from __future__ import annotations

import math

import pytest
import torch

from mtpp.metrics import ADE, FDE, LaneAccuracy, MinADE, MinFDE, displacement_metrics


def naive(batches, horizon_steps):
    """(ADE, FDE, minADE, minFDE) by explicit loops over samples, paths and steps."""
    ade = fde = min_ade = min_fde = 0.0
    n = 0
    for paths, probs, target in batches:
        for b in range(paths.shape[0]):
            per_path = []
            for k in range(paths.shape[1]):
                d = [math.dist(paths[b, k, t].tolist(), target[b, t].tolist()) for t in range(horizon_steps)]
                per_path.append((sum(d) / len(d), d[-1]))
            probs_b = probs[b].tolist()
            top = probs_b.index(max(probs_b))
            ade += per_path[top][0]
            fde += per_path[top][1]
            min_ade += min(p[0] for p in per_path)
            min_fde += min(p[1] for p in per_path)
            n += 1
    return ade / n, fde / n, min_ade / n, min_fde / n


def random_batches(k, sizes=(5, 3, 7), seed=0):
    g = torch.Generator().manual_seed(seed)
    out = []
    for b in sizes:
        target = torch.randn(b, 12, 2, generator=g).cumsum(1)
        paths = target[:, None] + torch.randn(b, k, 12, 2, generator=g) * 2.0
        probs = torch.ones(b, 1) if k == 1 else torch.rand(b, k, generator=g).softmax(-1)
        out.append((paths, probs, target))
    return out


@pytest.mark.parametrize("k", [3, 1])
@pytest.mark.parametrize("horizon_steps", [2, 7, 12])
def test_metrics_match_naive_loop(k, horizon_steps):
    batches = random_batches(k)
    metrics = [ADE(horizon_steps), FDE(horizon_steps), MinADE(horizon_steps), MinFDE(horizon_steps)]
    for paths, probs, target in batches:
        for m in metrics:
            m.update(paths, probs, target)
    got = [m.compute().item() for m in metrics]
    assert got == pytest.approx(naive(batches, horizon_steps), rel=1e-5)
    if k == 1:  # one path: top == min
        assert got[0] == pytest.approx(got[2]) and got[1] == pytest.approx(got[3])


def test_top_path_follows_probs():
    target = torch.zeros(1, 12, 2)
    paths = torch.stack([torch.full((12, 2), 3.0), torch.zeros(12, 2), torch.full((12, 2), 1.0)])[None]
    for probs, want in [([0.2, 0.7, 0.1], 0.0), ([0.6, 0.3, 0.1], 3.0 * math.sqrt(2)),
                        ([0.1, 0.2, 0.7], math.sqrt(2))]:
        m = FDE(12)
        m.update(paths, torch.tensor([probs]), target)
        assert m.compute().item() == pytest.approx(want)
    m = MinADE(12)
    m.update(paths, torch.tensor([[0.6, 0.3, 0.1]]), target)
    assert m.compute().item() == 0.0


def test_collection_keys_and_horizons():
    batches = random_batches(3)
    coll = displacement_metrics("test/")
    for paths, probs, target in batches:
        coll.update(paths, probs, target)
    res = coll.compute()
    want = {f"test/{name}_{t}s" for t in range(1, 7) for name in ("ADE", "FDE", "minADE_3", "minFDE_3")}
    assert set(res) == want
    for t in range(1, 7):
        ade, fde, min_ade, min_fde = naive(batches, 2 * t)
        assert res[f"test/ADE_{t}s"].item() == pytest.approx(ade, rel=1e-5)
        assert res[f"test/FDE_{t}s"].item() == pytest.approx(fde, rel=1e-5)
        assert res[f"test/minADE_3_{t}s"].item() == pytest.approx(min_ade, rel=1e-5)
        assert res[f"test/minFDE_3_{t}s"].item() == pytest.approx(min_fde, rel=1e-5)
    coll.reset()
    assert all(m.count.item() == 0 for m in coll.values())
    assert set(displacement_metrics("val/", num_paths=1).keys()) >= {"val/minADE_1_6s", "val/FDE_6s"}


def test_lane_accuracy():
    m = LaneAccuracy()
    m.update(torch.tensor([[0.1, 0.8, 0.1], [0.5, 0.2, 0.3]]), torch.tensor([1, 2]))
    m.update(torch.tensor([[0.0, 0.4, 0.6]]), torch.tensor([2]))
    assert m.compute().item() == pytest.approx(2 / 3)


def test_metric_attributes_and_validation():
    for cls in (ADE, FDE, MinADE, MinFDE):
        assert cls.is_differentiable is False and cls.higher_is_better is False and cls.full_state_update is False
        for bad in (0, -1, 2.0):
            with pytest.raises(ValueError, match="horizon_steps"):
                cls(bad)
    with pytest.raises(ValueError, match="exceeds"):
        ADE(13).update(torch.zeros(1, 3, 12, 2), torch.ones(1, 3), torch.zeros(1, 12, 2))
    with pytest.raises(ValueError, match="probs"):
        ADE(12).update(torch.zeros(1, 3, 12, 2), torch.ones(1, 2), torch.zeros(1, 12, 2))
    with pytest.raises(ValueError, match="expected"):
        ADE(12).update(torch.zeros(3, 12, 2), torch.ones(1, 3), torch.zeros(1, 12, 2))
    assert LaneAccuracy.higher_is_better is True
