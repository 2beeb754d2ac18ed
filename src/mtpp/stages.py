"""The stages above the training core: where a run's starting weights come from (`init_from`, or a cached
pre-training, `pretrain:` in conf/train.yaml), then `mtpp.fit.fit_and_test`.

    pretrain:
      overrides: [data=synthetic, trainer.max_epochs=8]   # train.py overrides of the pre-training run

The pre-training run is composed with the real Hydra from conf/train.yaml and those overrides, with the
*model config, processing (data.process) and augmentation (data.rotation, turn_upsampling, scale, mirror) of the
run itself* (so its weights always fit, and it learns from inputs made and augmented as the run's are), then
fitted by the core into `<paths.data_dir>/pretrain/<key>/`. The key hashes its composed config and the source of
the code that decides what it learns (`code_fingerprint`: models, data, sources, the world, the core; not this
runner), so the folds of a cross-validation and reruns share one pre-training. It is complete once `_COMPLETE`
names its best checkpoint (written atomically, last); an interrupted pre-training resumes from its `last.ckpt`.
"""

from __future__ import annotations

import hashlib
import json
import logging
import sys
import time
from pathlib import Path

from hydra.core.hydra_config import HydraConfig
from hydra.core.override_parser.overrides_parser import OverridesParser
from omegaconf import DictConfig, OmegaConf, open_dict

from mtpp.config_checks import check_config
from mtpp.errors import ConfigError
from mtpp.fit import fit_and_test
from mtpp.fsutil import write_json_atomic
from mtpp.models.module import FINETUNE_ONLY, OPTIMISER_KEYS
from mtpp.resume import ddp_child
from mtpp.rundir import lock, waiting_lock

log = logging.getLogger("mtpp.stages")
COMPLETE = "_COMPLETE"
AUGMENT_KEYS = ("rotation", "turn_upsampling", "scale", "mirror")  # data keys the pre-training takes from the run
INHERITED_DATA = ("data.process", *(f"data.{k}" for k in AUGMENT_KEYS))


def train(cfg: DictConfig) -> dict[str, float]:
    """Run `cfg`: resolve its starting weights (init_from, or its pre-training, trained unless cached), then fit
    and test it; returns the test metrics (metrics.json also names the pre-training: pretrain/*)."""
    started = time.perf_counter()
    if HydraConfig.initialized() and not ddp_child(sys.argv[1:]):  # a run of train.py: one training per folder
        lock(Path(HydraConfig.get().runtime.output_dir))  # held already where train.py was given hydra.run.dir
    check_config(cfg, "train")
    init_from = cfg.get("init_from")
    if cfg.model.get("freeze") and not (init_from or cfg.get("pretrain") or cfg.get("ckpt_path")):
        raise ConfigError(
            f"model.freeze={list(cfg.model.freeze)} keeps parts at their starting weights: give them with "
            "init_from=<ckpt> or pretrain (or set model.freeze=[])"
        )
    notes = {}
    if cfg.get("pretrain"):
        if init_from:
            raise ConfigError("init_from and pretrain both give the starting weights; set one of them (pretrain=null)")
        init_from, notes = pretrained_checkpoint(cfg)
    return fit_and_test(cfg, init_from, notes, started)


def _compose(overrides: list[str]) -> DictConfig:
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    from mtpp.cli import CONF_DIR

    if GlobalHydra.instance().is_initialized():  # inside train.py (or a test's compose context)
        return compose("train", overrides=overrides)
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        return compose("train", overrides=overrides)


def _parsed(overrides: list[str]) -> list:
    """Hydra's own parse of the override strings (key, value), so no key or number is read by hand."""
    try:
        return OverridesParser.create().parse_overrides(overrides)
    except Exception as e:  # a malformed override
        raise ConfigError(f"pretrain.overrides={overrides}: {str(e).splitlines()[0]}") from None


def pretrain_config(cfg: DictConfig) -> DictConfig:
    """The pre-training run's config: conf/train.yaml + `cfg.pretrain.overrides`, with `cfg`'s model (at its
    pre-training values of the model's fine-tune-only keys; optimiser keys may be overridden) and seed."""
    overrides = cfg.pretrain.get("overrides") if isinstance(cfg.pretrain, DictConfig) else None
    if overrides is None or isinstance(overrides, str):
        raise ConfigError("pretrain: must be {overrides: [train.py overrides, ...]} (e.g. [data=synthetic])")
    overrides = [str(o) for o in overrides]
    parsed = _parsed(overrides)
    optimiser = {f"model.{k}" for k in OPTIMISER_KEYS}
    rest = [text for text, o in zip(overrides, parsed) if o.key_or_group not in optimiser]
    keys = [o.key_or_group for o in parsed if o.key_or_group not in optimiser]
    if any(k.split(".")[0] in ("model", "pretrain", "init_from") for k in keys):
        raise ConfigError(
            "pretrain.overrides: the pre-training uses this run's model config; do not set model "
            f"(except {', '.join(sorted(optimiser))}), pretrain or init_from there"
        )
    if any(k == p or k.startswith(p + ".") for k in keys for p in INHERITED_DATA):
        raise ConfigError(
            "pretrain.overrides: the pre-training uses this run's processing and augmentation (data.process: the "
            "frame, history, lanes the model reads; data.rotation, data.turn_upsampling, data.scale, data.mirror); "
            "set them on the run itself"
        )
    try:
        pre = _compose(rest)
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
        for o in parsed:
            if o.key_or_group in optimiser:
                value = o.value()
                if isinstance(value, bool) or not isinstance(value, (int, float)):
                    raise ConfigError(f"pretrain.overrides: {o.input_line!r} must set a number")
                OmegaConf.update(pre, o.key_or_group, float(value))
        pre.seed, pre.pretrain, pre.init_from, pre.ckpt_path = cfg.seed, None, None, None
        pre.paths = OmegaConf.create(OmegaConf.to_container(cfg.paths, resolve=False))
        pre.task_name = "pretrain"
    return pre


def fingerprint_files() -> list[Path]:
    """The source that decides what a pre-training learns (models, data, the sources and the world generator, the
    training core); a commit elsewhere (this runner, docs, reports, other baselines) keeps the cache."""
    root = Path(__file__).resolve().parent
    code = {*root.glob("models/*.py"), *root.glob("data/*.py"), *root.glob("sources/**/*.py")}
    code |= {*root.glob("world/**/*.py"), root / "domain.py"}  # the generator; the scene model
    return sorted(code | {root / "fit.py"})


def code_fingerprint() -> str:
    """md5 of `fingerprint_files()`: a change there retrains."""
    return hashlib.md5(b"".join(p.read_bytes() for p in fingerprint_files())).hexdigest()[:12]


def pretrain_key(pre: DictConfig) -> str:
    body = {k: v for k, v in OmegaConf.to_container(pre, resolve=False).items() if k not in ("paths", "hydra")}
    blob = json.dumps(body, sort_keys=True, default=str) + "|" + code_fingerprint()
    return hashlib.md5(blob.encode()).hexdigest()[:10]


def pretrained_checkpoint(cfg: DictConfig) -> tuple[str, dict]:
    """(best checkpoint of the pre-training, metrics.json entries about it); trains it unless cached. Processes
    that need the same pre-training at once (parallel folds) take turns: one trains it, the others then reuse it. A
    DDP child process joins its rank-0 process's pre-training (which holds the turn) without waiting for it."""
    pre = pretrain_config(cfg)
    folder = Path(cfg.paths.data_dir) / "pretrain" / pretrain_key(pre)
    if ddp_child(sys.argv[1:]):
        return _pretrained(cfg, pre, folder)
    with waiting_lock(folder):
        return _pretrained(cfg, pre, folder)


def _pretrained(cfg: DictConfig, pre: DictConfig, folder: Path) -> tuple[str, dict]:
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
    fit_and_test(pre)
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
