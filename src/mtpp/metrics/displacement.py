"""Displacement metrics per horizon (ADE/FDE of the most probable path, minADE/minFDE over the K paths)
and lane accuracy, as tiny torchmetrics classes with summed states.

update(paths (B, K, T, 2), probs (B, K), target (B, T, 2)); a single-path baseline passes K = 1 and
probs of ones. At 2 Hz, the t-second horizon is the first 2t steps: ADE averages their displacements,
FDE takes the displacement at step 2t.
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
        raise ValueError(f"expected paths (B, K, T, 2) and target (B, T, 2), got {tuple(paths.shape)} "
                         f"and {tuple(target.shape)}")
    if min(paths.shape[2], target.shape[1]) < horizon_steps:
        raise ValueError(f"horizon of {horizon_steps} steps exceeds the paths ({paths.shape[2]}) or "
                         f"target ({target.shape[1]}) length")
    diff = paths[:, :, :horizon_steps] - target[:, None, :horizon_steps]  # (B, K, h, 2)
    return diff.float().norm(dim=-1)  # (B, K, h)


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

    def update(self, paths: torch.Tensor, probs: torch.Tensor, target: torch.Tensor) -> None:
        err = _errors(paths, target, self.horizon_steps)  # (B, K, h)
        err = err[..., -1] if self.final else err.mean(dim=-1)  # (B, K)
        if self.best_of_k:
            per_sample = err.min(dim=-1).values  # (B,)
        else:
            if probs.shape != err.shape:
                raise ValueError(f"probs {tuple(probs.shape)} must be (B, K) = {tuple(err.shape)}")
            per_sample = err.gather(1, probs.argmax(dim=-1, keepdim=True)).squeeze(1)  # (B,)
        self.sum += per_sample.sum()
        self.count += per_sample.numel()

    def compute(self) -> torch.Tensor:
        return self.sum / self.count


class ADE(_Displacement):
    """Average displacement error (m) of the most probable path over the first horizon_steps steps."""


class FDE(_Displacement):
    """Final displacement error (m) of the most probable path at step horizon_steps."""

    final = True


class MinADE(_Displacement):
    """Minimum over the K paths of the ADE (m)."""

    best_of_k = True


class MinFDE(_Displacement):
    """Minimum over the K paths of the FDE (m)."""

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
            raise ValueError(f"expected probs (B, K) and label (B,), got {tuple(probs.shape)} and "
                             f"{tuple(label.shape)}")
        self.correct += (probs.argmax(dim=-1) == label).sum()
        self.count += label.numel()

    def compute(self) -> torch.Tensor:
        return self.correct.float() / self.count


def displacement_metrics(prefix: str = "", num_paths: int = 3, horizons_s: tuple[int, ...] = HORIZONS_S,
                         steps_per_second: int = STEPS_PER_SECOND) -> MetricCollection:
    """ADE_{t}s, FDE_{t}s, minADE_{K}_{t}s, minFDE_{K}_{t}s for each horizon t (s), keys prefixed."""
    metrics: dict[str, Metric] = {}
    for t in horizons_s:
        steps = t * steps_per_second
        metrics[f"ADE_{t}s"] = ADE(steps)
        metrics[f"FDE_{t}s"] = FDE(steps)
        metrics[f"minADE_{num_paths}_{t}s"] = MinADE(steps)
        metrics[f"minFDE_{num_paths}_{t}s"] = MinFDE(steps)
    return MetricCollection(metrics, prefix=prefix, compute_groups=False)
