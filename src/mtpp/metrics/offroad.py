"""Off-road rate: the fraction of samples whose most probable path leaves the drivable area.

`offroad_flags` tests world-coordinate paths against each scene's drivable-area geometry (shapely,
vectorised per scene); `OffRoadRate` accumulates those flags with summed states. Unlike the devkit's
`nuscenes.eval.prediction.metrics.OffRoadRate` (all K modes, a 10 px/m raster, a spline through the
points), this checks the T predicted points of one path exactly against the polygons.
"""

from __future__ import annotations

import numpy as np
import shapely
import torch
from torchmetrics import Metric


def offroad_flags(paths_world: np.ndarray, scene_idx: np.ndarray, cache) -> tuple[np.ndarray, np.ndarray]:
    """Which paths have any point outside their scene's drivable area.

    Args:
        paths_world: (N, T, 2) world coordinates (m), one path per sample (e.g. the most probable one).
        scene_idx: (N,) scene index into the cache's scene table.
        cache: anything with `.drivable(scene_idx) -> shapely geometry | None` (a `SampleCache`).

    Returns:
        (offroad (N,) bool, known (N,) bool): `known` is False where the scene has no drivable geometry;
        those samples are not off-road and must be excluded from the rate (`OffRoadRate.update(..., known)`).
        A point exactly on the boundary counts as outside (shapely `contains`).
    """
    paths = np.asarray(paths_world, dtype=np.float64)
    scene_idx = np.asarray(scene_idx)
    if paths.ndim != 3 or paths.shape[-1] != 2 or scene_idx.shape != paths.shape[:1]:
        raise ValueError(f"expected paths (N, T, 2) and scene_idx (N,), got {paths.shape} and {scene_idx.shape}")
    offroad = np.zeros(len(paths), bool)
    known = np.zeros(len(paths), bool)
    for s in np.unique(scene_idx):
        rows = np.flatnonzero(scene_idx == s)
        geom = cache.drivable(int(s))
        if geom is None or geom.is_empty:
            continue
        shapely.prepare(geom)
        pts = paths[rows]  # (n, T, 2)
        inside = shapely.contains_xy(geom, pts[..., 0], pts[..., 1])  # (n, T)
        finite = np.isfinite(pts).all(-1)  # (n, T); NaN points count as outside
        offroad[rows] = ~(inside & finite).all(-1)
        known[rows] = True
    return offroad, known


class OffRoadRate(Metric):
    """Fraction of samples whose top path has any point outside the drivable area.

    update(offroad (B,) bool, known (B,) bool | None): samples with known=False (no drivable geometry)
    are excluded from the rate and counted in `excluded`.
    """

    is_differentiable = False
    higher_is_better = False
    full_state_update = False

    def __init__(self, **kwargs) -> None:
        super().__init__(**kwargs)
        self.add_state("offroad", default=torch.tensor(0, dtype=torch.long), dist_reduce_fx="sum")
        self.add_state("count", default=torch.tensor(0, dtype=torch.long), dist_reduce_fx="sum")
        self.add_state("excluded", default=torch.tensor(0, dtype=torch.long), dist_reduce_fx="sum")

    def update(self, offroad: torch.Tensor | np.ndarray, known: torch.Tensor | np.ndarray | None = None) -> None:
        offroad = torch.as_tensor(offroad, device=self.count.device)
        if offroad.dim() != 1 or offroad.dtype != torch.bool:
            raise ValueError(f"offroad must be a (B,) bool tensor, got {tuple(offroad.shape)} {offroad.dtype}")
        known = torch.ones_like(offroad) if known is None else torch.as_tensor(known, device=offroad.device)
        if known.shape != offroad.shape or known.dtype != torch.bool:
            raise ValueError(f"known must be a (B,) bool tensor like offroad, got {tuple(known.shape)} {known.dtype}")
        self.offroad += (offroad & known).sum()
        self.count += known.sum()
        self.excluded += (~known).sum()

    def compute(self) -> torch.Tensor:
        """The rate in [0, 1]; NaN when no sample had drivable geometry."""
        if self.count == 0:
            return torch.tensor(float("nan"))
        return self.offroad.float() / self.count
