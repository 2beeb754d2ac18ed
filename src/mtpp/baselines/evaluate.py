"""Score a physics baseline with the same metrics, on the same samples, as MTPP: the history-only ones
(mtpp.baselines.physics) and LANE_CV, constant velocity along the current lane (mtpp.baselines.lane_following)."""

from __future__ import annotations

from collections.abc import Callable, Iterable

import torch

from mtpp.baselines.lane_following import lane_following
from mtpp.baselines.physics import constant_acceleration, constant_velocity, ctrv, kalman_prediction
from mtpp.data.batch import Batch
from mtpp.metrics import displacement_metrics

BASELINES: dict[str, Callable] = {
    "cv": constant_velocity,
    "ca": constant_acceleration,
    "ctrv": ctrv,
    "kalman": kalman_prediction,
}
MAP_BASELINES: dict[str, Callable] = {"lane_cv": lane_following}  # these read the sample's lanes too
NAMES = (*BASELINES, *MAP_BASELINES)  # every baseline, in the order the tables list them


def baseline_paths(name: str, batch: Batch) -> torch.Tensor:
    """(B, 1, T, 2) single-path prediction of baseline `name` in the batch frame."""
    hist, steps = batch.history.double().cpu().numpy(), batch.future.shape[1]
    if name in MAP_BASELINES:
        lanes, mask = batch.lanes.double().cpu().numpy(), batch.lane_mask.cpu().numpy()
        pred = MAP_BASELINES[name](hist, lanes, mask, steps=steps, dt=0.5)  # (B, T, 2)
    elif name in BASELINES:
        pred = BASELINES[name](hist, steps=steps, dt=0.5)  # (B, T, 2)
    else:
        raise KeyError(f"unknown baseline {name!r}; choose from {sorted(BASELINES | MAP_BASELINES)}")
    return torch.as_tensor(pred, dtype=torch.float32)[:, None]


@torch.no_grad()
def evaluate_baseline(name: str, batches: Iterable[Batch], prefix: str = "test/") -> dict[str, float]:
    """ADE_{t}s / FDE_{t}s of baseline `name`'s single path at 1-6 s, keys prefixed. A single-path method
    has no minADE/minFDE keys (they would equal ADE/FDE), as in mtpp.compare."""
    metrics = displacement_metrics(prefix, num_paths=1, sync_on_compute=False)  # `batches` are all it scores
    for batch in batches:
        paths = baseline_paths(name, batch)
        metrics.update(paths, torch.ones(paths.shape[:2]), batch.future.float())
    return {k: float(v) for k, v in metrics.compute().items()}
