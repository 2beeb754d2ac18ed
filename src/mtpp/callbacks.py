"""Lightning callbacks of mtpp. `FiniteLossGuard` stops training on a NaN/inf loss with a message naming the
batch's sample rows and, where the DataModule has a cache, their (scene, instance, keyframe) ids.
`FitOffsetScale` fits model.offset_scale's per-step (per speed band) factors in closed form before the first epoch.

`MTPPModule.model_step` already raises `NonFiniteLossError` on a non-finite loss; the guard then only adds the
sample ids to that error. For any other module it does the check itself, before backward (so no NaN
gradient reaches the weights) and again at batch end, before this step's checkpoint is written (Lightning runs
ModelCheckpoint last): the last good checkpoint stays.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from typing import Any

import lightning as L
import numpy as np
import torch

from mtpp.errors import ConfigError, MTPPError, NonFiniteLossError

log = logging.getLogger(__name__)

SAMPLE_IDS_MARK = "samples (scene, instance, keyframe):"


def _loss_of(outputs: Any) -> torch.Tensor | None:
    if isinstance(outputs, torch.Tensor):
        return outputs
    if isinstance(outputs, dict) and isinstance(outputs.get("loss"), torch.Tensor):
        return outputs["loss"]
    return None


class FiniteLossGuard(L.Callback):
    """Raise `NonFiniteLossError` when the training loss is not finite, naming the first `max_ids` samples."""

    def __init__(self, max_ids: int = 5) -> None:
        if max_ids < 1:
            raise ValueError(f"max_ids must be >= 1, got {max_ids}")
        self.max_ids = max_ids
        self._rows: list[int] = []  # first cache rows of the current training batch
        self._size: int | None = None  # its number of samples

    def on_train_batch_start(
        self, trainer: L.Trainer, pl_module: L.LightningModule, batch: Any, batch_idx: int
    ) -> None:
        index = getattr(batch, "index", None)
        self._rows = index[: self.max_ids].tolist() if isinstance(index, torch.Tensor) else []
        self._size = len(index) if isinstance(index, torch.Tensor) else None

    def on_before_backward(self, trainer: L.Trainer, pl_module: L.LightningModule, loss: torch.Tensor) -> None:
        """Stop before a NaN gradient reaches the weights."""
        self._check(trainer, loss)

    def on_train_batch_end(
        self, trainer: L.Trainer, pl_module: L.LightningModule, outputs: Any, batch: Any, batch_idx: int
    ) -> None:
        """Fallback for losses that never went through backward (runs before this step's checkpoint)."""
        self._check(trainer, _loss_of(outputs))

    def _check(self, trainer: L.Trainer, loss: torch.Tensor | None) -> None:
        if loss is None or bool(torch.isfinite(loss.detach()).all()):
            return
        value = loss.detach().float().cpu().reshape(-1)[0].item()
        raise NonFiniteLossError(
            f"non-finite training loss {value} at step {trainer.global_step}; "
            f"{self.describe(trainer)}; the last good checkpoint is kept",
            stage="train",
        )

    def on_exception(self, trainer: L.Trainer, pl_module: L.LightningModule, exception: BaseException) -> None:
        """Add the sample ids to the module's own NonFiniteLossError (Lightning re-raises it)."""
        if (
            not isinstance(exception, NonFiniteLossError)
            or exception.stage != "train"
            or not self._rows
            or SAMPLE_IDS_MARK in str(exception)
        ):
            return
        ids = self.sample_ids(trainer)
        if ids:  # the same exception object is re-raised, so its message is what the CLI prints
            exception.args = (f"{exception}; {SAMPLE_IDS_MARK} {ids}",)

    def describe(self, trainer: L.Trainer) -> str:
        more = " ..." if self._size is not None and self._size > len(self._rows) else ""
        text = f"batch with sample index {self._rows}{more}" if self._rows else "batch without sample index"
        ids = self.sample_ids(trainer)
        return f"{text}, {SAMPLE_IDS_MARK} {ids}" if ids else text

    def sample_ids(self, trainer: L.Trainer) -> list[tuple[str, str, int]]:
        """(scene, instance, keyframe) of the remembered rows, if the DataModule has a SampleCache."""
        cache = getattr(getattr(trainer, "datamodule", None), "cache", None)
        if cache is None or not hasattr(cache, "sample_id"):
            return []
        try:
            return [cache.sample_id(r) for r in self._rows]
        except (IndexError, KeyError):  # rows that are not cache rows: ids unknown
            return []


class FitOffsetScale(L.Callback):
    """model.offset_scale: before the first epoch, set the per-step factors on the offsets from CV (one row per
    speed band, model.offset_bands) to their least-squares values on the training split (unaugmented, starting
    weights), then keep them fixed.

    For step t of a band, with o the decoded offset of the labelled path (factor 1) and r = truth - CV, the factor
    minimising the squared error sum |f o - r|^2 is f = sum <o, r> / sum <o, o> (over the band's samples and x,
    y); it is clamped at 0 (a shrinkage toward CV never flips the offsets). This is the exact minimiser of the
    training MSE that a gradient fit only approaches. `shrink` (multipliers in [0, 1], e.g. [0, 0.25, 0.5, 0.75,
    1]) then scales each band's factor at each step by the multiplier whose factors, fitted without one training
    scene, predict that scene best (displacement at that step, summed over the left-out scenes' samples): a
    nested leave-one-scene-out choice that keeps an offset only where it carries over to scenes it was not fitted
    on (a band with fewer than two training scenes takes the choice made on all bands pooled).
    None keeps the least-squares factors as they are. A run resumed from its own checkpoint keeps the factors it
    saved; a run of 0 epochs (the starting weights as they are) and a model without factors are left alone.
    experiment=real sets it as `callbacks.offset_scale_fit`; without it the optimiser fits the factors (at
    `model.offset_scale_lr`).
    """

    def __init__(self, shrink: Sequence[float] | None = None) -> None:
        if shrink is not None:
            if isinstance(shrink, (str, int, float)):
                raise ConfigError(f"callbacks.offset_scale_fit.shrink={shrink!r}: a list of multipliers, or null")
            shrink = sorted({float(m) for m in shrink})
            if not shrink or not all(0.0 <= m <= 1.0 for m in shrink):
                raise ConfigError(
                    f"callbacks.offset_scale_fit.shrink={shrink}: multipliers of the fitted factors, in [0, 1], "
                    "at least one (or null: none)"
                )
        self.shrink = shrink

    def on_fit_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        scale = getattr(getattr(pl_module, "net", None), "offset_scale", None)
        if scale is None or not trainer.max_epochs:
            return
        if not trainer.ckpt_path:  # a resumed run has its factors from its checkpoint: no refit
            dm = trainer.datamodule
            if dm is None or not hasattr(dm, "eval_dataloader") or getattr(dm, "cache", None) is None:
                raise MTPPError(
                    "callbacks.offset_scale_fit: fits on the training split of an MTPPDataModule; none is here"
                )
            scenes = torch.from_numpy(np.array(dm.cache.arrays["scene"], dtype=np.int64))  # (N,) scene per cache row
            factor = fit_offset_scale(pl_module, dm.eval_dataloader("train"), scenes, self.shrink)
            with torch.no_grad():
                scale.factor.copy_(factor)
            log.info("offset_scale: factors per band and step %s", [[round(float(f), 3) for f in r] for r in factor])
        # fixed, resumed or not: no gradient reaches them, so the optimiser (set up before this hook) leaves them
        scale.factor.requires_grad_(False)


@torch.no_grad()
def fit_offset_scale(
    pl_module: L.LightningModule, loader, scenes: torch.Tensor | None = None, shrink: Sequence[float] | None = None
) -> torch.Tensor:
    """(bands, T) the factors of `pl_module`'s offsets (its labelled paths) fitted on `loader`'s samples
    (`least_squares_factors`); `scenes` (cache rows -> scene) is needed for `shrink`."""
    net = pl_module.net
    was_training = pl_module.training
    pl_module.eval()
    saved = net.offset_scale.factor.detach().clone()
    net.offset_scale.factor.fill_(1.0)
    offsets, residuals, bands, rows = [], [], [], []
    try:
        for batch in loader:
            batch = batch.to(pl_module.device)
            out = pl_module(batch)
            label = pl_module.classification_target(out, batch)  # (B,)
            chosen = out.paths[torch.arange(len(batch), device=label.device), label]  # (B, T, 2)
            prior = net.prior_path(batch.features)  # (B, T, 2)
            offsets.append((chosen - prior).double().cpu())
            residuals.append((batch.future - prior).double().cpu())
            bands.append(net.offset_scale.band(net.speed(batch.features)).cpu())
            rows.append(batch.index.cpu())
    finally:
        net.offset_scale.factor.copy_(saved)
        pl_module.train(was_training)
    scene = None if scenes is None or shrink is None else scenes[torch.cat(rows)]
    return least_squares_factors(
        torch.cat(offsets), torch.cat(residuals), torch.cat(bands), len(saved), scene, shrink
    ).float()


def _ls(o: torch.Tensor, r: torch.Tensor, fallback: torch.Tensor) -> torch.Tensor:
    """(T,) per-step least-squares factor of offsets o on residuals r, both (N, T, 2), clamped at 0; `fallback`
    (T,) where the offsets are all zero (no samples)."""
    num, den = (o * r).sum(dim=(0, 2)), (o * o).sum(dim=(0, 2))
    return torch.where(den > 0, num / den.clamp(min=1e-12), fallback).clamp(min=0.0)


def _nested_multiplier(
    o: torch.Tensor, r: torch.Tensor, scene: torch.Tensor, grid: torch.Tensor
) -> torch.Tensor | None:
    """(T,) the multiplier of `grid` (G,) per step whose factors, refitted without each scene s of `scene` (N,),
    best predict s's samples (summed displacement over the left-out scenes' samples); None with fewer than two
    scenes (nothing to choose on)."""
    names = torch.unique(scene)
    if len(names) < 2:
        return None
    err = torch.zeros(len(grid), o.shape[1], dtype=o.dtype)  # (G, T)
    for name in names:
        held = scene == name
        f = _ls(o[~held], r[~held], torch.ones(o.shape[1], dtype=o.dtype))  # (T,) without the held-out scene
        pred = grid[:, None, None, None] * (f[:, None] * o[held])[None]  # (G, n, T, 2)
        err += (pred - r[held][None]).norm(dim=-1).sum(dim=1)
    return grid[err.argmin(dim=0)]  # the first (smallest) multiplier on a tie


def least_squares_factors(
    offsets: torch.Tensor,
    residuals: torch.Tensor,
    band: torch.Tensor,
    bands: int,
    scene: torch.Tensor | None = None,
    shrink: Sequence[float] | None = None,
) -> torch.Tensor:
    """(bands, T): per speed band and step, the least-squares factor f of `offsets` (N, T, 2) on `residuals`
    (N, T, 2) (truth - CV), over the samples of that band (`band` (N,) long); a band without offsets takes the
    factor fitted on all samples (and 1 where there are none at all). With `shrink` and `scene` (N,), each
    factor is multiplied by the multiplier m of `shrink` minimising, over the band's training scenes s, the
    summed displacement |m f_(-s) o - r| of scene s's samples at that step, with f_(-s) fitted without s. A band
    with fewer than two scenes takes the multipliers chosen so on all samples pooled (its own factors unchecked
    would be a one-scene fit); with fewer than two scenes in all, the factors stay as fitted (logged)."""
    ones = torch.ones(offsets.shape[1], dtype=offsets.dtype)
    pooled = _ls(offsets, residuals, ones)
    grid = None if shrink is None or scene is None else torch.tensor(sorted(shrink), dtype=offsets.dtype)
    pooled_choice = None if grid is None else _nested_multiplier(offsets, residuals, scene, grid)
    if grid is not None and pooled_choice is None:
        log.warning("offset_scale: fewer than two training scenes, so no nested choice: the factors are not shrunk")
    out = torch.empty(bands, offsets.shape[1], dtype=offsets.dtype)
    for k in range(bands):
        o, r = offsets[band == k], residuals[band == k]
        out[k] = _ls(o, r, pooled)
        if grid is None or pooled_choice is None:
            continue
        own = _nested_multiplier(o, r, scene[band == k], grid)
        out[k] = out[k] * (own if own is not None else pooled_choice)
    return out
