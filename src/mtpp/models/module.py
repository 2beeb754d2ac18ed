"""MTPPModule: the LightningModule that builds MTPPNet from plain values, trains it with the paper's loss
alpha * MSE(labelled path) + (1 - alpha) * CE(lane logits), and scores it with the displacement metrics."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import asdict

import lightning as L
import torch
import torch.nn.functional as F
from lightning.pytorch.loggers import TensorBoardLogger
from torchmetrics import SumMetric

from mtpp.data.batch import Batch
from mtpp.errors import ConfigError, NonFiniteLossError
from mtpp.metrics import LaneConfusion, displacement_metrics, lane_choice_scores
from mtpp.models.network import NET_KEYS, ModelOutput, MTPPNet, NetConfig, shared_size_errors
from mtpp.models.residual import FINETUNE_ONLY as HEAD_FINETUNE_ONLY
from mtpp.models.residual import STARTS_AT_IDENTITY
from mtpp.rules import check_table, integer, number, plain, positive

STAGES = ("train", "val", "test")
OPTIMISER_KEYS = ("lr", "lr_decay")  # model keys a pre-training may set differently from its run (no shapes)
# model keys that belong to a fine-tuning, at their pre-training values: what it freezes, the pre-training trains;
# and the CV-residual head's own (its factors start at 1 when a fine-tuning begins)
FINETUNE_ONLY = {"freeze": [], **HEAD_FINETUNE_ONLY}
# the allowed values of MTPPModule's own numeric settings (model.<name>; the network's are NetConfig's)
RULES = {
    "alpha": number(0, 1),  # weights MSE against CE
    "lr": positive(),
    "lr_decay": positive(1),
    "plot_every_n_epochs": integer(0),
    "mse_scale": positive(),  # the MSE (m^2) is divided by it
    "label_smoothing": number(0, 1, high_open=True),
    "offset_scale_lr": positive(),  # a learning rate
}


class MTPPModule(L.LightningModule):
    """Builds MTPPNet from NetConfig's keyword arguments (`MTPPModule(map_encoder="map", d_model=64)`), trains it.

    Args:
        alpha, lr, lr_decay, plot_every_n_epochs: the loss weight and optimiser (conf/model/_mtpp.yaml).
        freeze: names of the network's parts (motion_encoder, map_encoder, fusion, classifier, memory_proj,
            cond_proj, decoder, offset_scale) that are not trained, e.g. to fine-tune only the lane classifier.
        offset_scale_lr: the Adam rate of the per-step offset factors (model.offset_scale): a few hundred
            fine-tuning steps at the network's rate would leave them where they start.
        process: the data processing (`data.process`) the model is trained on, saved in the checkpoint so that
            eval and the Predictor feed it the same inputs; its sizes must equal the network's.
        **net: NetConfig fields. All hyper-parameters are plain values, so load_from_checkpoint rebuilds it.
    """

    # tensors a starting checkpoint (init_from) may lack: they start as the identity (model.offset_scale is the
    # fine-tuning's, a pre-training has none)
    start_at_identity: tuple[str, ...] = tuple(f"net.{p}" for p in STARTS_AT_IDENTITY)

    def __init__(
        self,
        *,
        alpha: float = 0.5,
        lr: float = 5e-4,
        lr_decay: float = 0.9999,
        plot_every_n_epochs: int = 1,
        process: Mapping | None = None,
        mse_scale: float = 1.0,
        label_smoothing: float = 0.0,
        freeze: Sequence[str] = (),
        offset_scale_lr: float = 1e-2,
        **net,
    ) -> None:
        super().__init__()
        values = dict(
            alpha=alpha, lr=lr, lr_decay=lr_decay, plot_every_n_epochs=plot_every_n_epochs, mse_scale=mse_scale
        )
        check_table(RULES, dict(values, label_smoothing=label_smoothing, offset_scale_lr=offset_scale_lr), "model.")
        unknown = sorted(set(net) - set(NET_KEYS))
        if unknown:
            raise ConfigError(
                f"model.{unknown[0]}: not a setting of MTPPModule (known: alpha, lr, lr_decay, "
                "plot_every_n_epochs, process, mse_scale, label_smoothing, freeze, offset_scale_lr, "
                f"{', '.join(NET_KEYS)})"
            )
        freeze = [str(f) for f in (list(freeze) if freeze is not None else [])]  # a ListConfig from Hydra too
        if net.get("offset_bands") is not None:  # a ListConfig from Hydra, a list from a checkpoint
            net["offset_bands"] = tuple(float(e) for e in net["offset_bands"])
        self.net_cfg = NetConfig(**net)
        process = plain(process)
        if process is not None:
            problems = shared_size_errors(asdict(self.net_cfg), process)
            if problems:
                raise ConfigError(problems[0])
        self.save_hyperparameters(
            {
                **asdict(self.net_cfg),
                "alpha": alpha,
                "lr": lr,
                "lr_decay": lr_decay,
                "plot_every_n_epochs": plot_every_n_epochs,
                "process": process,
                "mse_scale": mse_scale,
                "label_smoothing": label_smoothing,
                "freeze": freeze,
                "offset_scale_lr": offset_scale_lr,
            }
        )
        self.net = MTPPNet(self.net_cfg)
        parts = dict(self.net.named_children())
        parts.update(parts.pop("residual").named_children())  # the head's parts (offset_scale) are the network's
        for name in freeze:  # fine-tuning: these parts keep their (initial) weights
            if name not in parts:
                raise ConfigError(f"model.freeze: {name!r} is not a part of the network (parts: {', '.join(parts)})")
            parts[name].requires_grad_(False)
        self.val_metrics = displacement_metrics("val/", self.net_cfg.num_paths)
        self.test_metrics = displacement_metrics("test/", self.net_cfg.num_paths)
        self.val_samples, self.test_samples = SumMetric(), SumMetric()  # samples scored, over every process
        k = self.net_cfg.num_paths  # hits and labels per path label: every lane-choice score is derived from them
        self.val_confusion, self.test_confusion = LaneConfusion(k), LaneConfusion(k)

    def forward(self, batch: Batch, future: torch.Tensor | None = None) -> ModelOutput:
        """future (B, T, 2) turns on teacher forcing for NAR training; None rolls out."""
        return self.net(batch.features, batch.lanes, batch.lane_mask, batch.raster, future)

    def classification_target(self, out: ModelOutput, batch: Batch) -> torch.Tensor:
        """The lane label (lane mode), else the index of the path with least ADE (no gradient)."""
        if self.net_cfg.map_encoder == "lane":
            return batch.lane_label
        with torch.no_grad():
            ade = (out.paths - batch.future.unsqueeze(1)).norm(dim=-1).mean(dim=-1)  # (B, K)
            return ade.argmin(dim=-1)  # (B,)

    def loss(self, out: ModelOutput, batch: Batch) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """(loss, mse, ce, label): MSE (m^2) of the labelled path against the ground truth, CE (nats) of the
        logits; the loss is alpha * MSE / mse_scale + (1 - alpha) * CE (paper: mse_scale 1, no label smoothing).
        Label smoothing spreads its mass over the lanes that exist only (a padded lane's logit is -inf)."""
        label = self.classification_target(out, batch)  # (B,)
        chosen = out.paths[torch.arange(len(batch), device=label.device), label]  # (B, T, 2)
        mse = F.mse_loss(chosen, batch.future)
        ce = F.cross_entropy(out.logits, label)
        eps = self.hparams.get("label_smoothing", 0.0)
        fit = ce
        if eps > 0:
            logp = out.logits.log_softmax(dim=-1)  # (B, K), -inf on padded lanes
            exists = torch.isfinite(logp)
            uniform = -(logp.masked_fill(~exists, 0.0).sum(-1) / exists.sum(-1).clamp(min=1))  # (B,)
            fit = (1 - eps) * ce + eps * uniform.mean()
        alpha = self.hparams.alpha
        return alpha * mse / self.hparams.get("mse_scale", 1.0) + (1.0 - alpha) * fit, mse, ce, label

    def model_step(self, batch: Batch, stage: str) -> tuple[torch.Tensor, ModelOutput]:
        out = self(batch, future=batch.future if stage == "train" else None)
        loss, mse, ce, label = self.loss(out, batch)
        if not torch.isfinite(loss):
            bad = batch.index[:5].tolist()
            raise NonFiniteLossError(
                f"non-finite {stage} loss {loss.item()} (mse {mse.item()}, ce {ce.item()}) "
                f"at step {self.global_step}, batch with sample index {bad}"
                f"{' ...' if len(batch) > 5 else ''}: check these samples (a lane label "
                f"on a padded lane gives an infinite CE) or lower the learning rate",
                stage=stage,
            )
        b = len(batch)
        sync = stage != "train"  # val/test: epoch means over every process's share (summed once, at epoch end)
        self.log(f"{stage}/loss", loss, batch_size=b, prog_bar=True, sync_dist=sync)
        self.log(f"{stage}/mse", mse, batch_size=b, sync_dist=sync)
        self.log(f"{stage}/ce", ce, batch_size=b, sync_dist=sync)
        if stage != "train":
            metrics = self.val_metrics if stage == "val" else self.test_metrics
            # Lane mode: one path per candidate lane, and a padded lane's path does not exist (the mask
            # the network applies to the logits, all K for a lane-less sample). Learned modes: all valid.
            valid = (
                batch.lane_mask | ~batch.lane_mask.any(dim=-1, keepdim=True)
                if self.net_cfg.map_encoder == "lane"
                else None
            )
            metrics.update(out.paths, out.probs, batch.future, valid=valid)
            (self.val_confusion if stage == "val" else self.test_confusion).update(out.probs, label)
            self.log_dict(metrics, batch_size=b)
            samples = self.val_samples if stage == "val" else self.test_samples
            samples.update(torch.tensor(float(b)))
            self.log(f"{stage}/samples", samples, batch_size=b)
        return loss, out

    def _log_lane_choice(self, stage: str) -> None:
        """At an epoch's end, from the hits and labels per path label: `lane_acc` (the most probable path is the
        labelled one); in lane mode also `lane_acc_middle` (always the middle lane: the reference a lane classifier
        has to beat), balanced accuracy and side-lane recall (lane_choice_scores), and the hits and labels per lane
        (`lane_hits_k`, `lane_labels_k`) that let folds pool them exactly."""
        confusion = self.val_confusion if stage == "val" else self.test_confusion
        if not confusion.update_called:
            return
        hits, labels = confusion.compute().cpu()  # summed over the processes already
        scores = {"lane_acc": float(hits.sum() / labels.sum())}
        if self.net_cfg.map_encoder == "lane":
            scores["lane_acc_middle"] = float(labels[1] / labels.sum())
            scores |= lane_choice_scores(hits, labels)
            scores |= {f"lane_hits_{k}": float(h) for k, h in enumerate(hits)}
            scores |= {f"lane_labels_{k}": float(n) for k, n in enumerate(labels)}
        self.log_dict({f"{stage}/{key}": v for key, v in scores.items()})  # the same on every process
        confusion.reset()

    def on_validation_epoch_end(self) -> None:
        self._log_lane_choice("val")

    def on_test_epoch_end(self) -> None:
        self._log_lane_choice("test")

    def training_step(self, batch: Batch, batch_idx: int) -> torch.Tensor:
        loss, _ = self.model_step(batch, "train")
        self.log("lr", self.optimizers().param_groups[0]["lr"], batch_size=len(batch))
        return loss

    def validation_step(self, batch: Batch, batch_idx: int) -> None:
        _, out = self.model_step(batch, "val")
        if batch_idx == 0:
            self._maybe_plot(batch, out)

    def test_step(self, batch: Batch, batch_idx: int) -> None:
        self.model_step(batch, "test")

    def predict_step(self, batch: Batch, batch_idx: int) -> dict[str, torch.Tensor]:
        out = self(batch)
        return {"index": batch.index, "paths": out.paths, "probs": out.probs}  # frame coordinates (m)

    def _maybe_plot(self, batch: Batch, out: ModelOutput) -> None:
        every = self.hparams.plot_every_n_epochs
        if (
            not every
            or self.current_epoch % every
            or self.trainer.sanity_checking
            or not self.trainer.is_global_zero
            or not isinstance(self.logger, TensorBoardLogger)
        ):
            return
        from mtpp.models.plots import plot_predictions  # matplotlib only when plotting

        fig = plot_predictions(batch, out.paths, out.probs, samples=4)
        self.logger.experiment.add_figure("val/predictions", fig, global_step=self.global_step, close=True)

    def configure_optimizers(self):
        groups = self.net.residual.param_groups(self.parameters(), self.hparams.get("offset_scale_lr", 1e-2))
        optimizer = torch.optim.Adam(groups, lr=self.hparams.lr)
        scheduler = torch.optim.lr_scheduler.ExponentialLR(optimizer, gamma=self.hparams.lr_decay)
        return {"optimizer": optimizer, "lr_scheduler": {"scheduler": scheduler, "interval": "step"}}
