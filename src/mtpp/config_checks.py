"""Checks of the composed config, before anything is built: every setting against its allowed values (a
`ConfigError` naming the key and the range or choices), and the sizes the model shares with the data
(checkpoint files are checked in `mtpp.checkpoints`).

The rules (`mtpp.rules.Rule`) are stated next to their settings: `ProcessConfig` and `NetConfig` fields
(data.process.*, model.*), the tables `MTPPModule`'s and `MTPPDataModule`'s `RULES` (model.*, data.*), the choices
of data.split.kind (mtpp.data.split.KINDS); only the trainer's and the seed's, not ours, are stated here.
`RANGES` and `CHOICES` gather them under their config paths.
"""

from __future__ import annotations

import math

from omegaconf import DictConfig, ListConfig, OmegaConf

from mtpp.callbacks import PLATEAU_RULES
from mtpp.data import datamodule, split
from mtpp.data.samples import ProcessConfig
from mtpp.data.split import check_options as check_split_options
from mtpp.errors import ConfigError
from mtpp.models import module
from mtpp.models.network import NetConfig, shared_size_errors
from mtpp.rules import Rule, integer, number, rules_of

# settings that are not ours: Lightning's Trainer and the run's seed
OTHER_RULES: dict[str, Rule] = {
    "trainer.max_epochs": integer(-1),
    "trainer.max_steps": integer(-1),
    "trainer.gradient_clip_val": number(0),
    "trainer.log_every_n_steps": integer(1),
    "trainer.check_val_every_n_epoch": integer(1),
    "seed": integer(0, 2**32 - 1),
}
_ALL: dict[str, Rule] = {
    **{f"data.{k}": r for k, r in datamodule.RULES.items()},
    **{f"data.process.{k}": r for k, r in rules_of(ProcessConfig).items()},
    "data.split.kind": split.KINDS,
    **{f"model.{k}": r for k, r in rules_of(NetConfig).items()},
    **{f"model.{k}": r for k, r in module.RULES.items()},
    **OTHER_RULES,
    **{f"callbacks.early_stopping.{k}": r for k, r in PLATEAU_RULES.items()},
}
RANGES: dict[str, Rule] = {k: r for k, r in _ALL.items() if r.kind != "choice"}  # key -> numeric rule
CHOICES: dict[str, Rule] = {k: r for k, r in _ALL.items() if r.kind == "choice"}  # key -> allowed values


def check_config(cfg: DictConfig, task: str = "train") -> None:
    """Every knob of RANGES present in `cfg`, plus the rules that span keys; `task` is train | eval | compare."""
    for key, rule in RANGES.items():
        try:
            value = OmegaConf.select(cfg, key, throw_on_missing=False)
        except Exception as e:  # an interpolation that cannot be resolved
            raise ConfigError(f"{key}: cannot be resolved ({e})".replace("\n", " ")) from None
        if isinstance(value, (DictConfig, ListConfig)):
            raise ConfigError(f"{key}: must be {rule.span()}, got a {type(value).__name__}")
        rule.check(key, value)
    for key, rule in CHOICES.items():
        rule.check(key, OmegaConf.select(cfg, key, default=None))
    model = cfg.get("model")
    if model is not None and model.get("d_model") and model.get("heads") and model.d_model % model.heads:
        raise ConfigError(
            f"model.heads={model.heads} must divide model.d_model={model.d_model} "
            f"(each attention head gets d_model / heads channels)"
        )
    bands = [] if model is None else model.get("offset_bands", [])
    if (
        bands is None
        or isinstance(bands, (str, int, float))
        or not all(isinstance(e, (int, float)) and not isinstance(e, bool) for e in bands)
    ):
        raise ConfigError(f"model.offset_bands={bands!r}: a list of speeds in m/s ([] for one band, e.g. [8.0])")
    process = OmegaConf.select(cfg, "data.process", default=None)
    if model is not None and process is not None and "map_encoder" in model:
        problems = shared_size_errors(model, process)
        if problems:
            raise ConfigError(problems[0])
    split = OmegaConf.select(cfg, "data.split.ratios", default=None)
    if split is not None:
        r = list(split)
        if (
            len(r) != 3
            or not all(
                isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) and x >= 0 for x in r
            )
            or sum(r) <= 0
        ):
            raise ConfigError(
                f"data.split.ratios={r}: must be three numbers >= 0 (train, val, test) with a positive sum"
            )
        if r[0] == 0 and task == "train":
            raise ConfigError(f"data.split.ratios={r}: the train share is 0, so there is nothing to train on")
    kind = OmegaConf.select(cfg, "data.split.kind", default=None)
    if kind is not None:  # a setting the split kind would ignore
        check_split_options(
            kind, split, OmegaConf.select(cfg, "data.split.test", default=None), OmegaConf.select(cfg, "data.split.val")
        )
    if task == "train":
        trainer = cfg.get("trainer") or {}
        starts_trained = bool(cfg.get("init_from") or cfg.get("pretrain"))  # 0 epochs: score those weights as they are
        if (trainer.get("max_epochs") == 0 or trainer.get("max_steps") == 0) and not starts_trained:
            key = "trainer.max_epochs" if trainer.get("max_epochs") == 0 else "trainer.max_steps"
            raise ConfigError(
                f"{key}=0 trains nothing, and the untrained model would be reported as MTPP; "
                f"train at least one epoch, or score a checkpoint with eval.py ckpt_path=..."
            )
        steps = trainer.get("max_steps")
        if trainer.get("max_epochs") == -1 and (steps is None or steps == -1) and not trainer.get("max_time"):
            raise ConfigError(
                "trainer.max_epochs=-1 trains until it is stopped: bound the run with trainer.max_steps=N or "
                "trainer.max_time=DD:HH:MM:SS (a plateau rule alone is no bound), or give a number of epochs"
            )
    trainer = cfg.get("trainer") or {}
    if trainer.get("precision") is not None:
        import torch

        cuda = torch.cuda.is_available()
        bf16 = cuda and torch.cuda.is_bf16_supported()
        problem = precision_problem(str(trainer.precision), str(trainer.get("accelerator", "auto")), cuda, bf16)
        if problem:
            raise ConfigError(problem)
    if OmegaConf.select(cfg, "data._target_", default="").endswith("MTPPDataModule") and str(
        OmegaConf.select(cfg, "data.source._target_", default="")
    ).endswith("SyntheticSource"):
        from mtpp.world import check_world_params

        world = OmegaConf.select(cfg, "world", default=None)
        check_world_params(OmegaConf.to_container(world, resolve=True) if world is not None else {})


def precision_problem(precision: str, accelerator: str, cuda: bool, bf16: bool) -> str | None:
    """Why `trainer.precision` cannot run here (None: it can). trainer=gpu asks for bf16-mixed: bfloat16 has
    float32's range, so the model needs no loss scaling (the -inf of padded lanes and the CE stay finite), and
    Ampere or newer GPUs run it natively; CPUs run it too (slowly, in emulation where they lack bf16 units).
    Older GPUs (V100, T4) have no bf16: they need 16-mixed (float16 with loss scaling) or 32-true."""
    on_gpu = accelerator in ("gpu", "cuda") or (accelerator == "auto" and cuda)
    if precision.startswith("bf16") and on_gpu and cuda and not bf16:
        return (
            f"trainer.precision={precision}: this GPU has no bfloat16 (it needs compute capability 8.0, Ampere, "
            "or newer); set trainer.precision=16-mixed or 32-true"
        )
    return None
