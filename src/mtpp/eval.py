"""`python eval.py ckpt_path=... data=...`: score a checkpoint or a physics baseline, write metrics.json."""

from __future__ import annotations

import logging
from pathlib import Path

import hydra
import lightning as L
from hydra.core.hydra_config import HydraConfig
from hydra.utils import instantiate
from omegaconf import DictConfig, open_dict

from mtpp.checkpoints import check_checkpoint, check_trained_processing, input_differences
from mtpp.checkpoints import load_module as load_module_of
from mtpp.cli import CONF_DIR, check_group_options, provenance, run_guarded
from mtpp.config_checks import check_config
from mtpp.data.samples import ProcessConfig
from mtpp.errors import ConfigError, DataError
from mtpp.fsutil import write_json_atomic
from mtpp.predictions import baseline_predictions, concat, predictions_of, save_predictions
from mtpp.report.text import metric_table
from mtpp.rules import plain

log = logging.getLogger("mtpp.eval")


def command_line_keys(prefix: str) -> set[str] | None:
    """The keys under `prefix` (e.g. "data.process.") overridden on the command line; None outside @hydra.main."""
    if not HydraConfig.initialized():
        return None
    keys = (o.split("=", 1)[0].lstrip("+~") for o in HydraConfig.get().overrides.task)
    return {k[len(prefix) :].split(".", 1)[0] for k in keys if k.startswith(prefix)}


def use_checkpoint_process(cfg: DictConfig, ckpt: dict, path: str) -> None:
    """Set data.process to the processing saved in the checkpoint, except keys given on the command line (none
    outside @hydra.main); refuse, naming them, command-line keys that change the model's inputs."""
    hp = ckpt.get("hyper_parameters")
    if not isinstance(hp, dict):
        raise DataError(f"{path}: not an MTPP checkpoint (no hyper_parameters to rebuild the model from)")
    trained = hp.get("process")
    if trained is None:
        log.warning(
            "%s records no processing config (saved before checkpoints carried one): scoring it on "
            "data.process as configured",
            path,
        )
        return
    try:
        trained = ProcessConfig(**trained).to_dict()
    except (TypeError, ValueError) as e:
        raise DataError(f"{path}: its processing config does not fit this mtpp version ({e})") from None
    given = ProcessConfig(**plain(cfg.data.process)).to_dict()
    explicit = command_line_keys("data.process.") or set()
    merged = {**trained, **{k: given[k] for k in explicit if k in given}}
    diff = input_differences(trained, merged, hp.get("map_encoder", "lane"))
    if diff:
        raise ConfigError(
            f"{path}: the model was trained on data processed with {', '.join(diff)}: that changes "
            f"its inputs; drop those data.process settings (eval uses the checkpoint's processing)"
        )
    replaced = sorted(k for k in merged if merged[k] != given.get(k))
    if replaced:
        log.info("data.process from the checkpoint: %s", ", ".join(f"{k}={merged[k]!r}" for k in replaced))
    with open_dict(cfg):
        cfg.data.process = merged


def load_module(path: str, dm):
    """The MTPPModule of checkpoint `path` (`mtpp.checkpoints.load_module`: one-line errors for a missing, folder,
    truncated or foreign file, or tensors that do not fit its hyper-parameters); refused when the data's sizes
    (lanes, steps, raster) or processing differ from training."""
    model = load_module_of(path)
    check_trained_processing(model.hparams, dm.process.to_dict(), path)
    return model


def evaluate(cfg: DictConfig) -> dict[str, float]:
    check_config(cfg, "eval")
    out_dir = Path(cfg.paths.output_dir)
    L.seed_everything(cfg.seed, workers=True)
    if not cfg.get("baseline"):
        if not cfg.get("ckpt_path"):
            raise ConfigError("eval needs ckpt_path=<checkpoint> or baseline=cv|ca|ctrv|kalman|lane_cv")
        use_checkpoint_process(cfg, check_checkpoint(cfg.ckpt_path), cfg.ckpt_path)
    dm = instantiate(cfg.data)
    dm.prepare_data()
    dm.setup("test")
    if cfg.split not in ("train", "val", "test"):
        raise ConfigError(f"split={cfg.split!r}: must be train, val or test")
    if len(dm.rows[cfg.split]) == 0:
        raise DataError(
            f"the {cfg.split} split is empty (samples per split: {dm.split_sizes()}); change "
            f"data.split.ratios or split="
        )
    loader = dm.eval_dataloader(cfg.split)
    prefix = f"{cfg.split}/"
    rows = dm.rows[cfg.split]
    if cfg.get("baseline"):
        from mtpp.baselines.evaluate import evaluate_baseline

        metrics = evaluate_baseline(cfg.baseline, loader, prefix="test/")
        name = cfg.baseline.upper()
        pred = baseline_predictions(cfg.baseline, dm.cache, rows, dm.eval_batch_size) if cfg.save_predictions else None
    else:
        model = load_module(cfg.ckpt_path, dm)
        trainer = instantiate(cfg.trainer, default_root_dir=str(out_dir))
        if trainer.world_size > 1:
            raise ConfigError(
                f"eval scores in one process (trainer.devices={cfg.trainer.devices} gives {trainer.world_size}): "
                "set trainer.devices=1 (train.py tests on every process, each sample once)"
            )
        metrics = {k: float(v) for k, v in trainer.test(model, dataloaders=loader)[0].items()}
        name = "MTPP"
        pred = None
        if cfg.save_predictions:
            pred = concat(
                [
                    predictions_of(
                        dm.cache,
                        out["index"].cpu().numpy(),
                        out["paths"].cpu().numpy(),
                        out["probs"].cpu().numpy(),
                        frame=True,
                    )
                    for out in trainer.predict(model, dataloaders=loader)
                ]
            )
    if prefix != "test/":
        metrics = {prefix + k.split("/", 1)[1]: v for k, v in metrics.items()}
    if pred is not None:
        save_predictions(out_dir / "predictions.npz", pred)
    write_json_atomic(
        out_dir / "metrics.json",
        {
            **metrics,
            "choice/method": name,
            "choice/split": cfg.split,
            **dm.evaluation_choices,
            **provenance(),
            **{f"data/{k}": v for k, v in dm.report.items()},
        },
    )
    print(metric_table({name: metrics}, prefix=prefix))
    return metrics


@hydra.main(version_base="1.3", config_path=CONF_DIR, config_name="eval")
def _hydra_main(cfg: DictConfig) -> None:
    run_guarded(evaluate, cfg)


def main() -> None:
    """`mtpp-eval` / `python eval.py`: an unknown group option (data=foo) is one line and exit code 2 too."""
    check_group_options("eval")
    _hydra_main()


if __name__ == "__main__":
    main()
