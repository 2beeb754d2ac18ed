"""The training core: fit one composed config, test its best checkpoint, write metrics.json (with the fit's
budget, `stop/...`), print the table.

It knows nothing of stages: a pre-training or `init_from` is resolved above it (mtpp.stages), which hands it the
starting weights as `init_from`."""

from __future__ import annotations

import logging
import math
import platform
import time
from pathlib import Path

import lightning as L
import torch
from hydra.core.hydra_config import HydraConfig
from hydra.utils import instantiate
from lightning.pytorch.callbacks import Timer
from omegaconf import DictConfig

from mtpp.checkpoints import check_checkpoint, check_state_fits
from mtpp.cli import provenance
from mtpp.config_checks import check_config
from mtpp.errors import ConfigError
from mtpp.fsutil import write_json_atomic
from mtpp.report.text import summary_table
from mtpp.rundir import RunCheckpoints, check_same_data, data_identity, run_seconds

log = logging.getLogger("mtpp.fit")


def choices() -> dict[str, str]:
    """The config-group choices of this run (model, decoding, data, ...), for metrics.json and hparams."""
    try:
        ch = HydraConfig.get().runtime.choices
    except ValueError:  # composed outside @hydra.main (tests)
        return {}
    return {k: str(v) for k, v in ch.items() if not k.startswith("hydra") and v is not None}


def check_combination(cfg: DictConfig, dm) -> None:
    """Refuse configurations that cannot work, with a message that says what to change."""
    report = dm.cache.report
    encoder = cfg.model.get("map_encoder", "none")
    if encoder == "map" and report.get("samples_without_drivable_area", 0) >= report.get("kept", 0) > 0:
        raise ConfigError("model=map needs a drivable area, and this data source has none")
    if report.get("kept", 0) == 0:
        raise ConfigError("no samples survived lane processing (is there lane data?); see the cache's report.json")


def build_trainer(cfg: DictConfig, out_dir: Path, extra: list | None = None) -> L.Trainer:
    callbacks = [instantiate(c) for c in (cfg.get("callbacks") or {}).values() if c is not None] + list(extra or [])
    loggers = [instantiate(c) for c in (cfg.get("logger") or {}).values() if c is not None]
    return instantiate(cfg.trainer, callbacks=callbacks, logger=loggers or False, default_root_dir=str(out_dir))


def resolve_ckpt(ckpt_path: str | None, out_dir: Path, model=None, data: dict | None = None) -> str | None:
    """The checkpoint to resume from: "last" is <run dir>/checkpoints/last.ckpt. A file that is missing, a folder,
    unreadable, whose tensors do not fit `model`, or trained on other data than `data` (rundir.data_identity) is
    refused with one line."""
    if ckpt_path == "last":
        last = out_dir / "checkpoints" / "last.ckpt"
        if not last.exists():
            raise ConfigError(
                f"ckpt_path=last but {last} does not exist; rerun in that run's folder with hydra.run.dir=<run dir>"
            )
        ckpt_path = str(last)
    if ckpt_path is not None:
        ckpt = check_checkpoint(ckpt_path)
        if model is not None:
            check_state_fits(ckpt, ckpt_path, model)
        check_same_data(ckpt, ckpt_path, data)
    return ckpt_path


def wants_test(cfg: DictConfig, dm) -> bool:
    """cfg.test, unless the random split gives the test split no share (then testing is skipped, with a warning)."""
    if not cfg.get("test", True):
        return False
    if dm.split_cfg["kind"] == "scenes" and not dm.split_cfg.get("test"):
        log.warning("data.split.kind=scenes names no test scene: testing is skipped")
        return False
    if dm.split_cfg["kind"] == "random" and float(list(dm.split_cfg["ratios"])[2]) == 0:
        log.warning(
            "data.split.ratios=%s gives the test split no share: testing is skipped, metrics.json holds no "
            "test metrics",
            list(dm.split_cfg["ratios"]),
        )
        return False
    return True


def init_weights(model, path: str) -> None:
    """Fine-tuning: the weights of checkpoint `path` only (the optimiser, scheduler and epoch start afresh);
    a checkpoint that does not fit the model config is refused with one line naming the first tensor."""
    ckpt = check_checkpoint(path, key="init_from")
    check_state_fits(ckpt, path, model, optional=getattr(model, "start_at_identity", ()))
    model.load_state_dict(ckpt["state_dict"], strict=False)  # check_state_fits: all of it fits, none unexpected
    log.info("init_from: weights of %s (trained %s epochs); new optimiser", path, ckpt.get("epoch", "?"))


def fit_and_test(
    cfg: DictConfig, init_from: str | None = None, notes: dict | None = None, started: float | None = None
) -> dict[str, float]:
    """Fit `cfg` (resuming from `cfg.ckpt_path`; weights only from `init_from`), test its best checkpoint, write
    metrics.json (with `notes`, the stage runner's entries) and return the test metrics. `started`
    (time.perf_counter()) is when the run began, for run/seconds (default: now); run/fit_seconds is this fit's own
    time (without a pre-training, or the wait for another process's, that came before it)."""
    fit_started = time.perf_counter()
    started = fit_started if started is None else started
    check_config(cfg, "train")
    if init_from is None and (cfg.get("init_from") or cfg.get("pretrain")):  # they are the stages' to resolve
        raise ConfigError("fit_and_test: init_from / pretrain in the config are resolved by mtpp.stages.train")
    out_dir = Path(cfg.paths.output_dir)
    L.seed_everything(cfg.seed, workers=True)
    dm = instantiate(cfg.data)
    dm.prepare_data()
    dm.setup("fit")
    check_combination(cfg, dm)
    run_test = wants_test(cfg, dm)
    dm.check_splits(test=run_test)  # before training: an empty val/test split must not cost a training run
    log.info("data: %s", dm.report)
    model = instantiate(cfg.model)
    data = data_identity(dm)
    ckpt_path = resolve_ckpt(cfg.get("ckpt_path"), out_dir, model, data)
    if init_from and ckpt_path is None:  # a resumed run restores its own weights
        init_weights(model, str(init_from))
    trainer = build_trainer(cfg, out_dir, [RunCheckpoints(data, ckpt_path)])
    hparams = {"choices": choices(), "data_report": dm.report, "seed": cfg.seed}
    for lg in trainer.loggers:
        lg.log_hyperparams(hparams)
    trainer.fit(model, datamodule=dm, ckpt_path=ckpt_path)
    stopped = stop_facts(trainer)
    metrics: dict[str, float] = {}
    has_best = trainer.checkpoint_callback is not None and trainer.checkpoint_callback.best_model_path
    metrics_ckpt: dict = {
        "ckpt/best": str(trainer.checkpoint_callback.best_model_path) if has_best else None,
        "ckpt/init_from": str(init_from) if init_from else None,
        **(notes or {}),
    }
    if run_test:
        if has_best:
            tested = str(trainer.checkpoint_callback.best_model_path)
        else:
            tested = str(out_dir / "checkpoints" / "final.ckpt")
            trainer.save_checkpoint(tested)  # Lightning writes it in an fsspec transaction: temp file, then moved
            log.warning(
                "no best checkpoint was written (no validation ran after a checkpoint step?): testing the "
                "final weights, saved as %s (ckpt/tested)",
                tested,
            )
        results = trainer.test(model, datamodule=dm, ckpt_path="best" if has_best else None)
        metrics_ckpt["ckpt/tested"] = tested
        if not results:
            raise ConfigError(
                f"testing returned no metrics (test split sizes: {dm.split_sizes()}); check trainer.limit_test_batches"
            )
        metrics.update({k: float(v) for k, v in results[0].items()})
        metrics.update(baseline_metrics(cfg, dm, trainer))
    log_hparams_with_metrics(trainer, hparams, metrics)
    summary = {
        **metrics,
        **{f"choice/{k}": v for k, v in choices().items()},
        **dm.evaluation_choices,
        **{f"data/{k}": v for k, v in dm.report.items()},
        **provenance(),
        "run/baseline_rows": [str(b) for b in cfg.get("baseline_rows") or []],
        **metrics_ckpt,
        "run/seconds": run_seconds(out_dir, ckpt_path is not None, time.perf_counter() - started),
        "run/fit_seconds": round(time.perf_counter() - fit_started, 1),
        **stopped,
    }
    if not trainer.is_global_zero:  # data parallelism: every process holds the same metrics; rank 0 writes them
        return metrics
    write_json_atomic(out_dir / "metrics.json", summary)
    if metrics:
        print(summary_table(metrics, cfg.get("baseline_rows")))
        print(f"metrics written to {out_dir / 'metrics.json'}")
    return metrics


def stop_reason(trainer: L.Trainer) -> str:
    """Why this fit ended: plateau (callbacks.early_stopping), time_cap (trainer.max_time), max_steps, max_epochs,
    or stopped (something else set trainer.should_stop, e.g. a non-finite monitored metric)."""
    from mtpp.callbacks import PlateauStopping

    if any(isinstance(c, PlateauStopping) and c.plateaued() for c in trainer.callbacks):
        return "plateau"
    timer = next((c for c in trainer.callbacks if isinstance(c, Timer)), None)
    if timer is not None and timer.time_remaining() is not None and timer.time_remaining() <= 0:
        return "time_cap"
    if trainer.max_steps not in (None, -1) and trainer.global_step >= trainer.max_steps:
        return "max_steps"
    if trainer.max_epochs not in (None, -1) and trainer.current_epoch >= trainer.max_epochs:
        return "max_epochs"
    return "stopped"


def stop_facts(trainer: L.Trainer) -> dict:
    """metrics.json's `stop/` entries, the budget a table row states (the same keys as Trajectron++'s
    trajectron.json): why the fit ended, its steps, epochs and training wall minutes (the Timer's clock: validations
    included, setup not, resumes added up), the best validation (lowest val FDE@6s of val_curve.csv, the
    checkpoint that is tested), the number of validations and the device."""
    from mtpp.callbacks import PlateauStopping, ValCurve

    rule = next((c for c in trainer.callbacks if isinstance(c, PlateauStopping)), None)
    curve = next((c for c in trainer.callbacks if isinstance(c, ValCurve)), None)
    points = curve.points if curve is not None else []
    best = min(points, key=lambda p: p["val_FDE_6s"]) if points else None
    timer = next((c for c in trainer.callbacks if isinstance(c, Timer)), None)
    left = timer.time_remaining("train") if timer is not None else None  # None: no cap
    batches = trainer.num_training_batches
    device = trainer.strategy.root_device
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else platform.processor() or "cpu"
    return {
        "stop/reason": stop_reason(trainer),
        "stop/steps": int(trainer.global_step),
        "stop/epochs": round(trainer.global_step / batches, 3) if batches and math.isfinite(batches) else None,
        "stop/wall_minutes": round(timer.time_elapsed("train") / 60, 4) if timer is not None else None,
        "stop/best_step": best["step"] if best else None,
        "stop/best_val_FDE_6s": best["val_FDE_6s"] if best else None,
        "stop/validations": len(points),
        "stop/device": f"{trainer.world_size} x {device.type} ({name}, {torch.get_num_threads()} threads)",
        # the rule it ran under (null: not set)
        "stop/val_every_steps": int(trainer.val_check_batch) if trainer.check_val_every_n_epoch is None else None,
        "stop/patience": rule.patience if rule else None,
        "stop/min_delta": rule.relative_delta if rule else None,
        "stop/min_steps": rule.min_steps if rule else None,
        "stop/max_minutes": round((left + timer.time_elapsed("train")) / 60, 3) if left is not None else None,
    }


def log_hparams_with_metrics(trainer: L.Trainer, hparams: dict, metrics: dict[str, float]) -> None:
    """TensorBoard's HPARAMS tab shows runs side by side only when hparams come with metrics."""
    from lightning.pytorch.loggers import TensorBoardLogger

    keys = [f"test/{m}_{t}s" for m in ("ADE", "FDE") for t in (1, 3, 6)] + ["test/minFDE_3_6s", "test/lane_acc"]
    hp_metrics = {f"hp/{k.split('/', 1)[1]}": metrics[k] for k in keys if k in metrics}
    for lg in trainer.loggers:
        if isinstance(lg, TensorBoardLogger) and hp_metrics:
            lg.log_hyperparams(hparams, metrics=hp_metrics)


def baseline_metrics(cfg: DictConfig, dm, trainer: L.Trainer | None = None) -> dict[str, float]:
    """Physics baselines on exactly the test batches MTPP was scored on: the first `trainer.num_test_batches`
    of each process's share of the unshuffled test split (all of it for one process), so `limit_test_batches`
    applies to both. Every process scores every share (the baselines are cheap), so all hold the same rows."""
    import itertools

    from mtpp.baselines.evaluate import evaluate_baseline
    from mtpp.data.datamodule import gather

    world = 1 if trainer is None else int(trainer.world_size)
    limits = [None] * world
    if trainer is not None and trainer.num_test_batches:
        n = trainer.num_test_batches[0]
        limits = gather(None if n == float("inf") else int(n))  # a share's batch count, per rank

    def batches():
        for rank, limit in enumerate(limits):
            yield from itertools.islice(dm.eval_dataloader("test", (rank, world)), limit)

    out = {}
    for name in cfg.get("baseline_rows") or []:
        for k, v in evaluate_baseline(name, batches()).items():
            out[f"baseline/{name}/{k}"] = v
    return out
