"""Pre-training before a run (`pretrain:` in conf/train.yaml; `experiment=real` pre-trains on the synthetic world).

    pretrain:
      overrides: [data=synthetic, trainer.max_epochs=8]   # train.py overrides of the pre-training run

The pre-training run is composed with the real Hydra from conf/train.yaml and those overrides, with the
*model config, processing (data.process) and augmentation (data.rotation, turn_upsampling, scale) of the run
itself* (so its weights always fit, and it learns from inputs made and augmented as the run's are), then
trained in-process into `<paths.data_dir>/pretrain/<key>/`. The key hashes its composed config and the source
of the code that decides what it learns (`code_fingerprint`), so the folds of a cross-validation and reruns
share one pre-training. It is complete once `_COMPLETE` names its best checkpoint (written atomically, last);
an interrupted pre-training resumes from its `last.ckpt`.
"""

from __future__ import annotations

import hashlib
import json
import logging
import time
from pathlib import Path

from omegaconf import DictConfig, OmegaConf, open_dict

from mtpp.errors import ConfigError

log = logging.getLogger("mtpp.pretrain")
COMPLETE = "_COMPLETE"
AUGMENT_KEYS = ("rotation", "turn_upsampling", "scale", "mirror")  # data keys the pre-training takes from the run
INHERITED_DATA = ("data.process", *(f"data.{k}" for k in AUGMENT_KEYS))
OPTIMISER_KEYS = ("model.lr", "model.lr_decay")  # model keys the pre-training may set differently (shapes stay)
# model keys that belong to the fine-tuning, and their pre-training values: what it freezes, the pre-training
# trains; the offsets' per-step factors (and their speed bands) start at 1 when it begins (a pre-training has none)
FINETUNE_ONLY = {"freeze": [], "offset_scale": False, "offset_bands": []}


def _compose(overrides: list[str]) -> DictConfig:
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    from mtpp.cli import CONF_DIR

    if GlobalHydra.instance().is_initialized():  # inside train.py (or a test's compose context)
        return compose("train", overrides=overrides)
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        return compose("train", overrides=overrides)


def _number(text: str, override: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise ConfigError(f"pretrain.overrides: {override!r} must set a number") from None


def pretrain_config(cfg: DictConfig) -> DictConfig:
    """The pre-training run's config: conf/train.yaml + `cfg.pretrain.overrides`, with `cfg`'s model and seed."""
    overrides = cfg.pretrain.get("overrides") if isinstance(cfg.pretrain, DictConfig) else None
    if overrides is None or isinstance(overrides, str):
        raise ConfigError("pretrain: must be {overrides: [train.py overrides, ...]} (e.g. [data=synthetic])")
    overrides = [str(o) for o in overrides]
    optimiser = [o for o in overrides if o.split("=")[0] in OPTIMISER_KEYS]  # applied to the copied model
    overrides = [o for o in overrides if o not in optimiser]
    if any(o.split("=")[0].lstrip("+~").startswith(("model", "pretrain", "init_from")) for o in overrides):
        raise ConfigError(
            "pretrain.overrides: the pre-training uses this run's model config; do not set model "
            f"(except {', '.join(OPTIMISER_KEYS)}), pretrain or init_from there"
        )
    if any(o.split("=")[0].lstrip("+~").startswith(INHERITED_DATA) for o in overrides):
        raise ConfigError(
            "pretrain.overrides: the pre-training uses this run's processing and augmentation (data.process: the "
            "frame, history, lanes the model reads; data.rotation, data.turn_upsampling, data.scale, data.mirror); "
            "set them on the run itself"
        )
    try:
        pre = _compose(overrides)
    except Exception as e:  # an unknown group option or key in the overrides
        raise ConfigError(f"pretrain.overrides={overrides}: {str(e).splitlines()[0]}") from None
    with open_dict(pre):
        pre.model = OmegaConf.create(OmegaConf.to_container(cfg.model, resolve=False))
        for key, value in FINETUNE_ONLY.items():
            if key in pre.model:
                pre.model[key] = value
        pre.data.process = OmegaConf.create(OmegaConf.to_container(cfg.data.process, resolve=False))
        run_data = OmegaConf.to_container(cfg.data, resolve=True)
        for key in AUGMENT_KEYS:
            pre.data[key] = run_data[key]
        for o in optimiser:
            key, value = o.split("=", 1)
            OmegaConf.update(pre, key, _number(value, o))
        pre.seed, pre.pretrain, pre.init_from, pre.ckpt_path = cfg.seed, None, None, None
        pre.paths = OmegaConf.create(OmegaConf.to_container(cfg.paths, resolve=False))
        pre.task_name = "pretrain"
    return pre


def fingerprint_files() -> list[Path]:
    """The source that decides what a pre-training learns (models, data, the world generator, training); a commit
    elsewhere (docs, reports such as the realism and data summaries, other baselines) keeps the cache."""
    root = Path(__file__).resolve().parent
    code = {*root.glob("models/*.py"), *root.glob("data/*.py"), *root.glob("sources/**/*.py")}
    code |= {*root.glob("world/**/*.py"), root / "domain.py"}  # the generator; the scene model (was in data/)
    return sorted(code | {root / "train.py", root / "pretrain.py"})


def code_fingerprint() -> str:
    """md5 of `fingerprint_files()`: a change there retrains."""
    return hashlib.md5(b"".join(p.read_bytes() for p in fingerprint_files())).hexdigest()[:12]


def pretrain_key(pre: DictConfig) -> str:
    body = {k: v for k, v in OmegaConf.to_container(pre, resolve=False).items() if k not in ("paths", "hydra")}
    blob = json.dumps(body, sort_keys=True, default=str) + "|" + code_fingerprint()
    return hashlib.md5(blob.encode()).hexdigest()[:10]


def pretrained_checkpoint(cfg: DictConfig) -> tuple[str, dict]:
    """(best checkpoint of the pre-training, metrics.json entries about it); trains it unless cached."""
    from mtpp.fsutil import write_json_atomic
    from mtpp.train import train

    pre = pretrain_config(cfg)
    folder = Path(cfg.paths.data_dir) / "pretrain" / pretrain_key(pre)
    done = folder / COMPLETE
    if done.is_file():
        info = json.loads(done.read_text())
        if Path(info["ckpt"]).is_file():
            log.info("pretrain: cached %s (%s s when made)", info["ckpt"], info["seconds"])
            return info["ckpt"], {
                "pretrain/ckpt": info["ckpt"],
                "pretrain/seconds": info["seconds"],
                "pretrain/cached": True,
                "pretrain/overrides": info["overrides"],
            }
    folder.mkdir(parents=True, exist_ok=True)
    last = folder / "checkpoints" / "last.ckpt"
    with open_dict(pre):
        pre.paths.output_dir = str(folder)
        pre.ckpt_path = str(last) if last.is_file() else None  # an interrupted pre-training resumes
    log.info("pretrain: training into %s (%s)", folder, list(cfg.pretrain.overrides))
    started = time.perf_counter()
    train(pre)
    summary = json.loads((folder / "metrics.json").read_text())
    best = summary.get("ckpt/best")
    if not best:
        raise ConfigError(f"pretrain: the pre-training in {folder} wrote no best checkpoint (no validation ran?)")
    seconds = round(time.perf_counter() - started, 1)
    overrides = [str(o) for o in cfg.pretrain.overrides]
    write_json_atomic(done, {"ckpt": best, "seconds": seconds, "overrides": overrides})
    return best, {
        "pretrain/ckpt": best,
        "pretrain/seconds": seconds,
        "pretrain/cached": False,
        "pretrain/overrides": overrides,
    }
