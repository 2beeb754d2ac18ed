"""Lightning callbacks of mtpp. `FiniteLossGuard` stops training on a NaN/inf loss with a message naming the
batch's sample rows and, where the DataModule has a cache, their (scene, instance, keyframe) ids.

`MTPPModule.model_step` already raises `NonFiniteLossError` on a non-finite loss; the guard then only adds the
sample ids to that error. For any other module it does the check itself, before backward (so no NaN
gradient reaches the weights) and again at batch end, before this step's checkpoint is written (Lightning runs
ModelCheckpoint last): the last good checkpoint stays.
"""

from __future__ import annotations

import logging
from typing import Any

import lightning as L
import torch

from mtpp.errors import NonFiniteLossError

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
