"""Lightning callbacks of mtpp. `FiniteLossGuard` stops training on a NaN/inf loss with a message naming the
batch's sample rows and, where the DataModule has a cache, their (scene, instance, keyframe) ids.
`FitOffsetScale` fits model.offset_scale's per-step (per speed band) factors in closed form before the first epoch
(mtpp.models.residual.least_squares_factors). `PlateauStopping` is the stopping rule every learned method shares
(EarlyStopping with Trajectron++'s relative margin and minimum steps; docs/training-budget.md) and `ValCurve` writes
the learning curve, val_curve.csv, in the form Trajectron++'s runs write it too.

`MTPPModule.model_step` already raises `NonFiniteLossError` on a non-finite loss; the guard then only adds the
sample ids to that error. For any other module it does the check itself, before backward (so no NaN
gradient reaches the weights) and again at batch end, before this step's checkpoint is written (Lightning runs
ModelCheckpoint last): the last good checkpoint stays.
"""

from __future__ import annotations

import csv
import logging
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import lightning as L
import numpy as np
import torch
from lightning.pytorch.callbacks import EarlyStopping, Timer
from lightning.pytorch.callbacks.early_stopping import EarlyStoppingReason

from mtpp.errors import ConfigError, DataError, MTPPError, NonFiniteLossError
from mtpp.fsutil import atomic_write
from mtpp.models.residual import fit_lane_prior, fit_offset_ridge, fit_offset_scale
from mtpp.rules import Rule, check_table, integer, number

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

    With model.lane_prior, each band's factors shrink toward CV or toward LANE_CV (constant velocity along the car's
    own lane), whichever the same nested leave-one-training-scene-out scores better (models.residual.
    lane_or_cv_factors); the choice is saved with the model.

    model.offset_ridge instead: the head's linear correction (models.residual.OffsetRidge) is fitted by ridge
    regression on the same samples, its strength per speed band chosen from `lambdas` by the same nested
    leave-one-training-scene-out (`ridge_weights`), then kept fixed.
    experiment=real sets it as `callbacks.offset_scale_fit`; without it the optimiser fits the factors (at
    `model.offset_scale_lr`).
    """

    def __init__(self, shrink: Sequence[float] | None = None, lambdas: Sequence[float] | None = None) -> None:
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
        if lambdas is not None:
            if isinstance(lambdas, (str, int, float)) or not lambdas or any(float(v) <= 0 for v in lambdas):
                raise ConfigError(
                    f"callbacks.offset_scale_fit.lambdas={lambdas!r}: ridge strengths > 0, at least one (or null)"
                )
            lambdas = sorted({float(v) for v in lambdas})
        self.lambdas = lambdas

    def on_fit_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        head = getattr(getattr(pl_module, "net", None), "residual", None)
        if getattr(head, "offset_ridge", None) is not None and trainer.max_epochs:
            self._fit_ridge(trainer, pl_module, head.offset_ridge)
            return
        scale = getattr(head, "offset_scale", None)
        if scale is None or not trainer.max_epochs:
            return
        if not trainer.ckpt_path:  # a resumed run has its factors from its checkpoint: no refit
            dm, scenes = self._training_split(trainer)
            if head.lane_weight is not None:  # model.lane_prior: each band's target, CV or LANE_CV, chosen too
                factor, weight = fit_lane_prior(pl_module, dm.eval_dataloader("train"), scenes, self.shrink)
                with torch.no_grad():
                    head.lane_weight.copy_(weight)
                log.info("lane_prior: LANE_CV (1) or CV (0) per band %s", [int(w) for w in weight])
            else:
                factor = fit_offset_scale(pl_module, dm.eval_dataloader("train"), scenes, self.shrink)
            with torch.no_grad():
                scale.factor.copy_(factor)
            log.info("offset_scale: factors per band and step %s", [[round(float(f), 3) for f in r] for r in factor])
        # fixed, resumed or not: no gradient reaches them, so the optimiser (set up before this hook) leaves them
        scale.factor.requires_grad_(False)

    def _fit_ridge(self, trainer: L.Trainer, pl_module: L.LightningModule, ridge) -> None:
        if self.lambdas is None:
            raise ConfigError(
                "callbacks.offset_scale_fit.lambdas: model.offset_ridge needs ridge strengths to choose from"
            )
        if not trainer.ckpt_path:  # a resumed run has its weights from its checkpoint: no refit
            dm, scenes = self._training_split(trainer)
            weight = fit_offset_ridge(pl_module, dm.eval_dataloader("train"), scenes, self.lambdas)
            with torch.no_grad():
                ridge.weight.copy_(weight)
        ridge.weight.requires_grad_(False)

    @staticmethod
    def _training_split(trainer: L.Trainer):
        """(the run's MTPPDataModule, (N,) scene per cache row): what both fits read."""
        dm = trainer.datamodule
        if dm is None or not hasattr(dm, "eval_dataloader") or getattr(dm, "cache", None) is None:
            raise MTPPError("callbacks.offset_scale_fit: fits on the training split of an MTPPDataModule; none is here")
        return dm, torch.from_numpy(np.array(dm.cache.arrays["scene"], dtype=np.int64))


# the plateau rule's settings (callbacks.early_stopping in experiment=budget; mtpp.config_checks checks them too)
PLATEAU_RULES: dict[str, Rule] = {
    "patience": integer(1),  # validations in a row without a gain
    "min_delta": number(0, 1, high_open=True),  # relative gain that counts
    "min_steps": integer(0),  # optimizer steps before a plateau may stop the run
}


class PlateauStopping(EarlyStopping):
    """Lightning's EarlyStopping with Trajectron++'s plateau rule (mtpp.baselines.trajectron.fit): a validation is
    an improvement only by a *relative* margin, current < best - min_delta * |best| (mode min; the first one always
    is), `patience` validations in a row without one stop the training, but not before `min_steps` optimizer steps
    (the count runs on meanwhile, as Trajectron++'s does). Its best score and count are saved in the checkpoints, so a
    resumed run (ckpt_path=last) continues the count. The metric is the synced (all processes) validation mean."""

    def __init__(
        self,
        monitor: str = "val/FDE_6s",
        patience: int = 5,
        min_delta: float = 0.005,
        min_steps: int = 0,
        mode: str = "min",
        verbose: bool = True,
    ) -> None:
        values = {"patience": patience, "min_delta": min_delta, "min_steps": min_steps}
        for name, value in values.items():
            if value is None:
                raise ConfigError(f"callbacks.early_stopping.{name}=None: must be {PLATEAU_RULES[name].span()}")
        check_table(PLATEAU_RULES, values, "callbacks.early_stopping.")
        super().__init__(monitor=monitor, patience=patience, mode=mode, verbose=verbose, check_on_train_epoch_end=False)
        self.relative_delta = float(min_delta)
        self.min_steps = min_steps
        self.stopped_step: int | None = None  # optimizer step at which this run's plateau stop came
        self._step = 0

    def on_fit_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        """A resumed run has its count back (from the checkpoint) but has not stopped yet."""
        self.stopping_reason, self.stopped_step = EarlyStoppingReason.NOT_STOPPED, None

    def _run_early_stopping_check(self, trainer: L.Trainer) -> None:
        self._step = trainer.global_step
        super()._run_early_stopping_check(trainer)

    def _evaluate_stopping_criteria(self, current: torch.Tensor) -> tuple[bool, str | None]:
        best = float(self.best_score)
        margin = self.relative_delta * abs(best) if math.isfinite(best) else 0.0
        self.min_delta = margin if self.monitor_op == torch.gt else -margin  # EarlyStopping's signed absolute delta
        stop, reason = super()._evaluate_stopping_criteria(current)
        if stop and self.stopping_reason == EarlyStoppingReason.PATIENCE_EXHAUSTED and self._step < self.min_steps:
            self.stopping_reason = EarlyStoppingReason.NOT_STOPPED
            return False, f"{reason.split(' Signaling')[0]} No stop before step {self.min_steps} (min_steps)."
        if stop:
            self.stopped_step = self._step
        return stop, reason

    def plateaued(self) -> bool:
        """Whether this fit ended at a plateau (not at a non-finite metric, a cap or the epochs' end)."""
        return self.stopping_reason == EarlyStoppingReason.PATIENCE_EXHAUSTED


# The learning curve of a run, the same file for every learned method (MTPP here, Trajectron++ in
# mtpp.baselines.trajectron.fit): one row per validation during training; wall_minutes is the training clock when
# that validation began (Lightning's Timer for MTPP; setup and data loading excluded, earlier validations included,
# resumes added up).
VAL_CURVE = "val_curve.csv"
VAL_CURVE_FIELDS = ("step", "epoch", "wall_minutes", "val_FDE_6s")
CURVE_TAG = "val/FDE_6s_vs_wall_seconds"  # TensorBoard scalar: val FDE@6s with the step = whole seconds of that clock


def write_val_curve(path: str | Path, points: list[dict]) -> Path:
    """`points` (dicts of VAL_CURVE_FIELDS) as CSV, written atomically."""

    def write(f) -> None:
        w = csv.DictWriter(f, fieldnames=VAL_CURVE_FIELDS, lineterminator="\n")
        w.writeheader()
        w.writerows({k: p[k] for k in VAL_CURVE_FIELDS} for p in points)

    return atomic_write(path, write)


def read_val_curve(path: str | Path) -> list[dict]:
    """The rows of a val_curve.csv (step an int, the rest floats); a missing or malformed file is a DataError."""
    path = Path(path)
    try:
        with path.open(newline="") as f:
            reader = csv.DictReader(f)
            if tuple(reader.fieldnames or ()) != VAL_CURVE_FIELDS:
                raise DataError(f"{path}: not a learning curve (columns {reader.fieldnames}, want {VAL_CURVE_FIELDS})")
            return [{k: int(r[k]) if k == "step" else float(r[k]) for k in VAL_CURVE_FIELDS} for r in reader]
    except OSError as e:
        raise DataError(f"{path}: cannot read the learning curve ({e.strerror})") from None
    except (ValueError, TypeError) as e:
        raise DataError(f"{path}: a row that is not numbers ({e})") from None


def run_timer(trainer: L.Trainer) -> Timer:
    """The run's training clock: the Timer callback (callbacks.timer, which is also trainer.max_time's cap)."""
    timer = next((c for c in trainer.callbacks if isinstance(c, Timer)), None)
    if timer is None:
        raise ConfigError("callbacks.val_curve needs the run's clock: keep callbacks.timer (Lightning's Timer)")
    return timer


class ValCurve(L.Callback):
    """Write `path` (val_curve.csv) after every validation during training: the step, the epoch (fractional), the
    training wall clock in minutes and the validation `monitor`; and the TensorBoard scalar CURVE_TAG. The points
    are saved in the checkpoints, so a resumed run rewrites the file as far as its checkpoint, then goes on."""

    def __init__(self, path: str, monitor: str = "val/FDE_6s") -> None:
        self.path = Path(path)
        self.monitor = monitor
        self.points: list[dict] = []
        self._seconds = 0.0  # the clock when the current validation began

    def state_dict(self) -> dict[str, Any]:
        return {"points": [dict(p) for p in self.points]}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self.points = [dict(p) for p in state_dict.get("points", [])]

    def on_fit_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        run_timer(trainer)
        if trainer.is_global_zero:
            write_val_curve(self.path, self.points)  # a resume: the curve as far as its checkpoint

    def on_validation_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        self._seconds = run_timer(trainer).time_elapsed("train")

    def on_validation_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        value = trainer.callback_metrics.get(self.monitor)
        if trainer.sanity_checking or trainer.state.fn != "fit" or value is None:
            return
        batches = trainer.num_training_batches
        epoch = trainer.global_step / batches if batches and math.isfinite(batches) else float(trainer.current_epoch)
        point = {
            "step": int(trainer.global_step),
            "epoch": round(epoch, 4),
            "wall_minutes": round(self._seconds / 60, 4),
            "val_FDE_6s": round(float(value), 6),
        }
        self.points.append(point)
        if not trainer.is_global_zero:
            return
        write_val_curve(self.path, self.points)
        from lightning.pytorch.loggers import TensorBoardLogger

        for lg in trainer.loggers:
            if isinstance(lg, TensorBoardLogger):
                lg.experiment.add_scalar(CURVE_TAG, point["val_FDE_6s"], round(self._seconds))
