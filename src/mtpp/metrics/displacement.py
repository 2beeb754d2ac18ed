"""Displacement metrics per horizon (ADE/FDE of the most probable path, minADE/minFDE over the K paths)
and lane accuracy, as tiny torchmetrics classes with summed states.

update(paths (B, K, T, 2), probs (B, K), target (B, T, 2), valid (B, K) bool | None = None); a
single-path baseline passes K = 1 and probs of ones. At 2 Hz, the t-second horizon is the first 2t
steps: ADE averages their displacements, FDE takes the displacement at step 2t.

`valid` says which of the K paths exist. MTPP decodes one path per candidate lane, and a padded lane
(lane_mask False, probability exactly 0) still gets a decoded path: it is not a prediction and must not
count. minADE/minFDE take the minimum over the valid paths only (an invalid path's error is +inf), and
ADE/FDE take the most probable *valid* path. valid=None means every path counts (learned modes,
baselines). A sample with no valid path has no error to score and raises ValueError (rather than being
skipped or counted as infinite), naming the offending batch rows.
"""

from __future__ import annotations

from typing import Final

import torch
from torchmetrics import Metric, MetricCollection

STEPS_PER_SECOND: Final[int] = 2  # nuScenes keyframes, 2 Hz
HORIZONS_S: Final[tuple[int, ...]] = (1, 2, 3, 4, 5, 6)


def _errors(paths: torch.Tensor, target: torch.Tensor, horizon_steps: int) -> torch.Tensor:
    """Per-step displacement (B, K, h) over the first `horizon_steps` steps."""
    if paths.dim() != 4 or target.dim() != 3 or paths.shape[-1] != 2:
        raise ValueError(
            f"expected paths (B, K, T, 2) and target (B, T, 2), got {tuple(paths.shape)} and {tuple(target.shape)}"
        )
    if min(paths.shape[2], target.shape[1]) < horizon_steps:
        raise ValueError(
            f"horizon of {horizon_steps} steps exceeds the paths ({paths.shape[2]}) or "
            f"target ({target.shape[1]}) length"
        )
    diff = paths[:, :, :horizon_steps] - target[:, None, :horizon_steps]  # (B, K, h, 2)
    return diff.float().norm(dim=-1)  # (B, K, h)


def _check_valid(valid: torch.Tensor | None, shape: torch.Size, device: torch.device) -> torch.Tensor | None:
    """valid (B, K) bool on `device`, or None; ValueError if malformed or a sample has no valid path."""
    if valid is None:
        return None
    if valid.dtype != torch.bool or valid.shape != shape:
        raise ValueError(f"valid must be a (B, K) = {tuple(shape)} bool tensor, got {tuple(valid.shape)} {valid.dtype}")
    valid = valid.to(device)
    empty = (~valid.any(dim=-1)).nonzero().flatten()
    if empty.numel():
        rows = empty[:5].tolist()
        raise ValueError(
            f"{empty.numel()} sample(s) have no valid path (batch rows {rows}"
            f"{' ...' if empty.numel() > 5 else ''}): there is no prediction to score"
        )
    return valid


class _Displacement(Metric):
    is_differentiable = False
    higher_is_better = False
    full_state_update = False
    final: bool = False  # FDE (last step) or ADE (mean over steps)
    best_of_k: bool = False  # min over paths, or the most probable path

    def __init__(self, horizon_steps: int, **kwargs) -> None:
        super().__init__(**kwargs)
        if not isinstance(horizon_steps, int) or horizon_steps < 1:
            raise ValueError(f"horizon_steps must be a positive int, got {horizon_steps!r}")
        self.horizon_steps = horizon_steps
        self.add_state("sum", default=torch.tensor(0.0), dist_reduce_fx="sum")
        self.add_state("count", default=torch.tensor(0, dtype=torch.long), dist_reduce_fx="sum")

    def update(
        self, paths: torch.Tensor, probs: torch.Tensor, target: torch.Tensor, valid: torch.Tensor | None = None
    ) -> None:
        """paths (B, K, T, 2), probs (B, K), target (B, T, 2); valid (B, K) bool marks the paths that
        exist (None: all). Raises ValueError if a sample has no valid path."""
        err = _errors(paths, target, self.horizon_steps)  # (B, K, h)
        err = err[..., -1] if self.final else err.mean(dim=-1)  # (B, K)
        valid = _check_valid(valid, err.shape, err.device)  # (B, K) bool | None
        if self.best_of_k:
            if valid is not None:
                err = err.masked_fill(~valid, float("inf"))  # a path that does not exist never wins
            per_sample = err.min(dim=-1).values  # (B,)
        else:
            if probs.shape != err.shape:
                raise ValueError(f"probs {tuple(probs.shape)} must be (B, K) = {tuple(err.shape)}")
            if valid is not None:  # the most probable among the valid paths
                probs = probs.to(err.device)
                probs = (probs if probs.is_floating_point() else probs.float()).masked_fill(~valid, float("-inf"))
            per_sample = err.gather(1, probs.argmax(dim=-1, keepdim=True).to(err.device)).squeeze(1)  # (B,)
        self.sum += per_sample.sum()
        self.count += per_sample.numel()

    def compute(self) -> torch.Tensor:
        return self.sum / self.count


class ADE(_Displacement):
    """Average displacement error (m) of the most probable (valid) path over the first horizon_steps steps."""


class FDE(_Displacement):
    """Final displacement error (m) of the most probable (valid) path at step horizon_steps."""

    final = True


class MinADE(_Displacement):
    """Minimum over the K paths (the valid ones, where `valid` is given) of the ADE (m)."""

    best_of_k = True


class MinFDE(_Displacement):
    """Minimum over the K paths (the valid ones, where `valid` is given) of the FDE (m)."""

    final = True
    best_of_k = True


class LaneAccuracy(Metric):
    """Fraction of samples whose most probable path is the labelled one. update(probs (B, K), label (B,))."""

    is_differentiable = False
    higher_is_better = True
    full_state_update = False

    def __init__(self, **kwargs) -> None:
        super().__init__(**kwargs)
        self.add_state("correct", default=torch.tensor(0, dtype=torch.long), dist_reduce_fx="sum")
        self.add_state("count", default=torch.tensor(0, dtype=torch.long), dist_reduce_fx="sum")

    def update(self, probs: torch.Tensor, label: torch.Tensor) -> None:
        if probs.dim() != 2 or label.shape != probs.shape[:1]:
            raise ValueError(f"expected probs (B, K) and label (B,), got {tuple(probs.shape)} and {tuple(label.shape)}")
        self.correct += (probs.argmax(dim=-1) == label).sum()
        self.count += label.numel()

    def compute(self) -> torch.Tensor:
        return self.correct.float() / self.count


class LaneConfusion(Metric):
    """Per lane label k (0 left, 1 middle, 2 right of K): how many samples carry it and how many of those the most
    probable path got right, summed (over processes too). update(probs (B, K), label (B,)); compute() is
    (2, K) long: hits, then labels. `lane_choice_scores` turns them into balanced accuracy and side recall."""

    is_differentiable = False
    higher_is_better = True
    full_state_update = False

    def __init__(self, num_classes: int = 3, **kwargs) -> None:
        super().__init__(**kwargs)
        self.num_classes = num_classes
        self.add_state("hits", default=torch.zeros(num_classes, dtype=torch.long), dist_reduce_fx="sum")
        self.add_state("labels", default=torch.zeros(num_classes, dtype=torch.long), dist_reduce_fx="sum")

    def update(self, probs: torch.Tensor, label: torch.Tensor) -> None:
        if probs.dim() != 2 or label.shape != probs.shape[:1] or probs.shape[1] != self.num_classes:
            raise ValueError(
                f"expected probs (B, {self.num_classes}) and label (B,), got {tuple(probs.shape)} and "
                f"{tuple(label.shape)}"
            )
        hit = probs.argmax(dim=-1) == label
        self.labels += torch.bincount(label, minlength=self.num_classes)
        self.hits += torch.bincount(label[hit], minlength=self.num_classes)

    def compute(self) -> torch.Tensor:
        return torch.stack([self.hits, self.labels])


def lane_choice_scores(hits, labels, middle: int = 1) -> dict[str, float]:
    """From per-label hits and counts (K,) each: `lane_bacc`, the mean over the labels present of their recall
    (balanced accuracy: always-middle scores 1/labels present), and `lane_recall_side`, the share of the samples
    whose label is not the middle lane that the classifier gets right (NaN without any)."""
    hits, labels = torch.as_tensor(hits, dtype=torch.float64), torch.as_tensor(labels, dtype=torch.float64)
    present = labels > 0
    side = torch.ones_like(labels, dtype=torch.bool)
    side[middle] = False
    bacc = (hits[present] / labels[present]).mean() if present.any() else torch.tensor(float("nan"))
    n_side = labels[side].sum()
    recall = hits[side].sum() / n_side if n_side > 0 else torch.tensor(float("nan"))
    return {"lane_bacc": float(bacc), "lane_recall_side": float(recall)}


def displacement_metrics(
    prefix: str = "",
    num_paths: int = 3,
    horizons_s: tuple[int, ...] = HORIZONS_S,
    steps_per_second: int = STEPS_PER_SECOND,
    **metric_kwargs,
) -> MetricCollection:
    """ADE_{t}s, FDE_{t}s, minADE_{K}_{t}s, minFDE_{K}_{t}s for each horizon t (s), keys prefixed.

    With num_paths == 1 (a single-path method) there are no min keys: minADE_1 would equal ADE. Update the
    collection as one metric: update(paths, probs, target, valid=None). `metric_kwargs` go to every metric
    (torchmetrics' own, e.g. sync_on_compute=False for a score that one process computes on every sample)."""
    if not isinstance(num_paths, int) or num_paths < 1:
        raise ValueError(f"num_paths must be a positive int, got {num_paths!r}")
    metrics: dict[str, Metric] = {}
    for t in horizons_s:
        steps = t * steps_per_second
        metrics[f"ADE_{t}s"] = ADE(steps, **metric_kwargs)
        metrics[f"FDE_{t}s"] = FDE(steps, **metric_kwargs)
        if num_paths > 1:
            metrics[f"minADE_{num_paths}_{t}s"] = MinADE(steps, **metric_kwargs)
            metrics[f"minFDE_{num_paths}_{t}s"] = MinFDE(steps, **metric_kwargs)
    return MetricCollection(metrics, prefix=prefix, compute_groups=False)
