"""Displacement metrics and lane accuracy against a naive Python loop, accumulated over batches."""

from __future__ import annotations

import math

import pytest
import torch

from mtpp.metrics import ADE, FDE, LaneAccuracy, LaneConfusion, MinADE, MinFDE, displacement_metrics, lane_choice_scores


def naive(batches, horizon_steps):
    """(ADE, FDE, minADE, minFDE) by explicit loops over samples, paths and steps. A batch is
    (paths, probs, target) or (paths, probs, target, valid); only valid paths count (None: all)."""
    ade = fde = min_ade = min_fde = 0.0
    n = 0
    for paths, probs, target, *rest in batches:
        valid = rest[0] if rest else None
        for b in range(paths.shape[0]):
            per_path = {}
            for k in range(paths.shape[1]):
                if valid is not None and not valid[b, k]:
                    continue
                d = [math.dist(paths[b, k, t].tolist(), target[b, t].tolist()) for t in range(horizon_steps)]
                per_path[k] = (sum(d) / len(d), d[-1])
            top = max(per_path, key=lambda k: probs[b, k].item())  # first of ties, as argmax
            ade += per_path[top][0]
            fde += per_path[top][1]
            min_ade += min(p[0] for p in per_path.values())
            min_fde += min(p[1] for p in per_path.values())
            n += 1
    return ade / n, fde / n, min_ade / n, min_fde / n


def random_batches(k, sizes=(5, 3, 7), seed=0, masked=False):
    """Random batches; masked=True adds a valid (B, K) mask like MTPP's lane mask (at least one lane,
    padded lanes of probability exactly 0)."""
    g = torch.Generator().manual_seed(seed)
    out = []
    for b in sizes:
        target = torch.randn(b, 12, 2, generator=g).cumsum(1)
        paths = target[:, None] + torch.randn(b, k, 12, 2, generator=g) * 2.0
        probs = torch.ones(b, 1) if k == 1 else torch.rand(b, k, generator=g).softmax(-1)
        if not masked:
            out.append((paths, probs, target))
            continue
        valid = torch.rand(b, k, generator=g) < 0.5
        valid[torch.arange(b), torch.randint(k, (b,), generator=g)] = True
        probs = probs.masked_fill(~valid, 0.0)
        probs = probs / probs.sum(-1, keepdim=True)
        out.append((paths, probs, target, valid))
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
    for probs, want in [([0.2, 0.7, 0.1], 0.0), ([0.6, 0.3, 0.1], 3.0 * math.sqrt(2)), ([0.1, 0.2, 0.7], math.sqrt(2))]:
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
    single = set(displacement_metrics("val/", num_paths=1).keys())  # one path: no min keys, as compare
    assert single == {f"val/{name}_{t}s" for t in range(1, 7) for name in ("ADE", "FDE")}
    with pytest.raises(ValueError, match="num_paths"):
        displacement_metrics("val/", num_paths=0)


def test_lane_accuracy():
    m = LaneAccuracy()
    m.update(torch.tensor([[0.1, 0.8, 0.1], [0.5, 0.2, 0.3]]), torch.tensor([1, 2]))
    m.update(torch.tensor([[0.0, 0.4, 0.6]]), torch.tensor([2]))
    assert m.compute().item() == pytest.approx(2 / 3)


def test_lane_confusion_balanced_accuracy_and_side_recall():
    """Labels 1, 1, 1, 0, 2; predicted 1, 1, 0, 1, 2: middle recall 2/3, left 0/1, right 1/1."""
    m = LaneConfusion(3)
    probs = torch.tensor([[0.1, 0.8, 0.1], [0.2, 0.7, 0.1], [0.6, 0.3, 0.1]])
    m.update(probs, torch.tensor([1, 1, 1]))
    m.update(torch.tensor([[0.1, 0.8, 0.1], [0.1, 0.2, 0.7]]), torch.tensor([0, 2]))
    hits, labels = m.compute()
    assert hits.tolist() == [0, 2, 1] and labels.tolist() == [1, 3, 1]
    scores = lane_choice_scores(hits, labels)
    assert scores["lane_bacc"] == pytest.approx((0 + 2 / 3 + 1) / 3)
    assert scores["lane_recall_side"] == pytest.approx(1 / 2)
    always_middle = lane_choice_scores([0, 3, 0], [1, 3, 1])  # the reference: 1 / labels present, no side hits
    assert always_middle == {"lane_bacc": pytest.approx(1 / 3), "lane_recall_side": 0.0}
    only_middle = lane_choice_scores([0, 4, 0], [0, 4, 0])  # absent labels do not count; no side samples: NaN
    assert only_middle["lane_bacc"] == 1.0 and math.isnan(only_middle["lane_recall_side"])
    with pytest.raises(ValueError, match=r"expected probs \(B, 3\)"):
        m.update(torch.zeros(2, 4), torch.tensor([0, 1]))


def test_crossval_pools_lane_choice_from_counts():
    """Folds pool hits and labels, not their per-fold scores: 1/1 side hits of fold a and 0/3 of fold b is 1/4."""
    from mtpp.crossval import pooled_lane_choice

    a = {"test/lane_hits_0": 1, "test/lane_hits_1": 5, "test/lane_hits_2": 0}
    a |= {"test/lane_labels_0": 1, "test/lane_labels_1": 5, "test/lane_labels_2": 0}
    b = {"test/lane_hits_0": 0, "test/lane_hits_1": 9, "test/lane_hits_2": 0}
    b |= {"test/lane_labels_0": 1, "test/lane_labels_1": 10, "test/lane_labels_2": 2}
    got = pooled_lane_choice([a, b])
    assert got["lane_recall_side"] == pytest.approx(1 / 4) and got["lane_labels"] == [2, 15, 2]
    assert got["lane_bacc"] == pytest.approx((1 / 2 + 14 / 15 + 0) / 3)
    assert pooled_lane_choice([a, {"test/ADE_1s": 1.0}]) == {}  # a fold without the counts: nothing pooled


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


def padded_lane_batch():
    """One sample whose padded (invalid) right lane is the exact future; the real lanes are off by 1 m
    (left, most probable) and 2 m (middle) everywhere, with the padded lane's probability exactly 0."""
    target = torch.stack([torch.arange(12.0), torch.zeros(12)], dim=-1)[None]  # (1, 12, 2)
    offsets = torch.tensor([1.0, 2.0, 0.0])  # m, lateral
    paths = target[:, None] + torch.stack([torch.zeros(3), offsets], dim=-1)[None, :, None]  # (1, 3, 12, 2)
    probs = torch.tensor([[0.7, 0.3, 0.0]])
    valid = torch.tensor([[True, True, False]])
    return paths, probs, target, valid


def test_padded_lane_never_counts():
    paths, probs, target, valid = padded_lane_batch()
    for cls in (MinADE, MinFDE):
        m = cls(12)
        m.update(paths, probs, target, valid)
        assert m.compute().item() == pytest.approx(1.0)  # min over the left (1 m) and middle (2 m) lanes
        m = cls(12)
        m.update(paths, probs, target)  # without valid every path counts: the padded one wins (old value)
        assert m.compute().item() == 0.0
    # the most probable path among the valid ones, even if probs would favour an invalid path
    m = ADE(12)
    m.update(paths, torch.tensor([[0.2, 0.3, 0.5]]), target, valid)
    assert m.compute().item() == pytest.approx(2.0)
    m = ADE(12)
    m.update(paths, torch.tensor([[0.2, 0.3, 0.5]]), target)
    assert m.compute().item() == 0.0
    coll = displacement_metrics("test/")
    coll.update(paths, probs, target, valid=valid)
    res = coll.compute()
    for t in range(1, 7):
        assert res[f"test/ADE_{t}s"].item() == pytest.approx(1.0)
        assert res[f"test/minADE_3_{t}s"].item() == pytest.approx(1.0)
        assert res[f"test/minFDE_3_{t}s"].item() == pytest.approx(1.0)
    assert naive([(paths, probs, target, valid)], 12) == pytest.approx((1.0, 1.0, 1.0, 1.0))


@pytest.mark.parametrize("horizon_steps", [2, 7, 12])
def test_masked_metrics_match_naive_loop(horizon_steps):
    batches = random_batches(3, masked=True)
    assert any(not v.all() for *_, v in batches) and all(v.any(-1).all() for *_, v in batches)
    metrics = [ADE(horizon_steps), FDE(horizon_steps), MinADE(horizon_steps), MinFDE(horizon_steps)]
    unmasked = [MinADE(horizon_steps), MinFDE(horizon_steps)]
    for paths, probs, target, valid in batches:
        for m in metrics:
            m.update(paths, probs, target, valid)
        for m in unmasked:
            m.update(paths, probs, target)
    got = [m.compute().item() for m in metrics]
    want = naive(batches, horizon_steps)
    assert got == pytest.approx(want, rel=1e-5)
    old = naive([b[:3] for b in batches], horizon_steps)
    assert [m.compute().item() for m in unmasked] == pytest.approx(old[2:], rel=1e-5)
    assert old[2] < want[2]  # counting the padded lanes' paths made minADE look better than it is
    # an all-True mask is the same as none
    ref = MinADE(horizon_steps)
    paths, probs, target, valid = batches[0]
    ref.update(paths, probs, target, torch.ones_like(valid))
    m = MinADE(horizon_steps)
    m.update(paths, probs, target)
    assert ref.compute().item() == m.compute().item()


def test_valid_validation():
    paths, probs, target, valid = padded_lane_batch()
    for cls in (ADE, FDE, MinADE, MinFDE):
        with pytest.raises(ValueError, match="no valid path"):
            cls(12).update(paths, probs, target, torch.zeros_like(valid))
        with pytest.raises(ValueError, match="bool"):
            cls(12).update(paths, probs, target, valid.float())
        with pytest.raises(ValueError, match="valid must be"):
            cls(12).update(paths, probs, target, valid[:, :2])
