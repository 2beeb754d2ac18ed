"""Checks of the composed config, before anything is built: every numeric knob against its allowed range
(a `ConfigError` naming the key and the range), and the sizes the model shares with the data (checkpoint files
are checked in `mtpp.checkpoints`).

A rule is one row of `RANGES`: key -> (kind, low, high), where kind is "int" or "float", low/high are
inclusive bounds (None = open), and a "(" prefix on the kind makes the low bound exclusive (> low).
"""

from __future__ import annotations

import math
from collections.abc import Mapping

from omegaconf import DictConfig, ListConfig, OmegaConf

from mtpp.errors import ConfigError

INT, FLOAT, POS_FLOAT = "int", "float", "(float"  # POS_FLOAT: > low
RANGES: dict[str, tuple[str, float | None, float | None]] = {
    "data.batch_size": (INT, 1, None),
    "data.eval_batch_size": (INT, 1, None),
    "data.num_workers": (INT, 0, None),
    "data.process_workers": (INT, 1, None),
    "data.turn_upsampling": (INT, 1, None),
    "data.max_train_samples": (INT, 1, None),
    "data.max_eval_samples": (INT, 1, None),
    "data.process.history_steps": (INT, 1, None),
    "data.process.future_steps": (INT, 1, None),
    "data.process.max_angle_deg": (FLOAT, 0, 180),
    "data.process.points_ahead": (INT, 1, None),
    "data.process.spacing": (POS_FLOAT, 0, None),
    "data.process.on_lane_distance": (FLOAT, 0, None),
    "data.process.lane_radius": (POS_FLOAT, 0, None),
    "data.process.max_join_distance": (POS_FLOAT, 0, None),
    "data.process.max_join_angle_deg": (POS_FLOAT, 0, 180),
    "data.process.min_side_offset": (FLOAT, 0, None),
    "data.process.raster_size": (INT, 0, None),
    "data.process.raster_extent": (POS_FLOAT, 0, None),
    "data.process.raster_resolution": (POS_FLOAT, 0, None),
    "data.process.turn_threshold_deg": (FLOAT, 0, 180),
    "data.process.min_direction_speed": (FLOAT, 0, None),
    "model.d_model": (INT, 1, None),
    "model.encoder_layers": (INT, 1, None),
    "model.decoder_layers": (INT, 1, None),
    "model.heads": (INT, 1, None),
    "model.ff_dim": (INT, 1, None),
    "model.dropout": (FLOAT, 0, 0.99),
    "model.fusion_dim": (INT, 1, None),
    "model.map_dim": (INT, 1, None),
    "model.history_features": (INT, 1, None),
    "model.future_steps": (INT, 1, None),
    "model.num_paths": (INT, 1, None),
    "model.lane_points": (INT, 2, None),
    "model.raster_size": (INT, 0, None),
    "model.classifier_dim": (INT, 1, None),
    "model.generator_dim": (INT, 1, None),
    "model.position_scale": (POS_FLOAT, 0, None),
    "model.alpha": (FLOAT, 0, 1),
    "model.lr": (POS_FLOAT, 0, None),
    "model.lr_decay": (POS_FLOAT, 0, 1),
    "model.plot_every_n_epochs": (INT, 0, None),
    "trainer.max_epochs": (INT, -1, None),
    "trainer.max_steps": (INT, -1, None),
    "trainer.gradient_clip_val": (FLOAT, 0, None),
    "trainer.log_every_n_steps": (INT, 1, None),
    "trainer.check_val_every_n_epoch": (INT, 1, None),
    "seed": (INT, 0, 2**32 - 1),
}

CHOICES: dict[str, tuple] = {
    "data.process.smoothing": ("filter", "none", "track", False),
    "data.process.target": ("raw", "smoothed"),
    "data.process.frame": ("translation", "heading"),
    "data.process.extension": ("geometric", "graph"),
    "data.split.kind": ("random", "challenge", "scenes"),
    "model.map_encoder": ("none", "map", "lane"),
    "model.decoding": ("ar", "nar"),
}


def plain(cfg):
    """A DictConfig or mapping as plain dicts, resolved (None stays None): a DictConfig left in the hparams
    breaks weights_only checkpoint loading."""
    if cfg is None or isinstance(cfg, (DictConfig, ListConfig)):
        return None if cfg is None else OmegaConf.to_container(cfg, resolve=True)
    return {k: plain(v) if isinstance(v, (Mapping, DictConfig)) else v for k, v in dict(cfg).items()}


def _span(kind: str, lo, hi) -> str:
    word = "an integer" if kind == INT else "a number"
    if hi is None:
        return f"{word} {'>' if kind.startswith('(') else '>='} {lo}"
    return f"{word} in {'(' if kind.startswith('(') else '['}{lo}, {hi}]"


def check_value(key: str, value, kind: str, lo, hi) -> None:
    """ConfigError naming `key` and the allowed range when `value` is outside it (None passes: 'unset')."""
    if value is None:
        return
    number = isinstance(value, (int, float)) and not isinstance(value, bool)
    ok = number and math.isfinite(value) and (kind != INT or float(value).is_integer())
    if ok:
        ok = (value > lo if kind.startswith("(") else value >= lo) if lo is not None else True
        ok = ok and (hi is None or value <= hi)
    if not ok:
        raise ConfigError(f"{key}={value!r}: must be {_span(kind, lo, hi)}")


def check_config(cfg: DictConfig, task: str = "train") -> None:
    """Every knob of RANGES present in `cfg`, plus the rules that span keys; `task` is train | eval | compare."""
    for key, (kind, lo, hi) in RANGES.items():
        try:
            value = OmegaConf.select(cfg, key, throw_on_missing=False)
        except Exception as e:  # an interpolation that cannot be resolved
            raise ConfigError(f"{key}: cannot be resolved ({e})".replace("\n", " ")) from None
        if isinstance(value, (DictConfig, ListConfig)):
            raise ConfigError(f"{key}: must be {_span(kind, lo, hi)}, got a {type(value).__name__}")
        check_value(key, value, kind, lo, hi)
    for key, allowed in CHOICES.items():
        value = OmegaConf.select(cfg, key, default=None)
        if value is not None and value not in allowed:
            raise ConfigError(f"{key}={value!r}: must be one of {', '.join(str(a) for a in allowed if a is not False)}")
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
    if task == "train":
        trainer = cfg.get("trainer") or {}
        starts_trained = bool(cfg.get("init_from") or cfg.get("pretrain"))  # 0 epochs: score those weights as they are
        if (trainer.get("max_epochs") == 0 or trainer.get("max_steps") == 0) and not starts_trained:
            key = "trainer.max_epochs" if trainer.get("max_epochs") == 0 else "trainer.max_steps"
            raise ConfigError(
                f"{key}=0 trains nothing, and the untrained model would be reported as MTPP; "
                f"train at least one epoch, or score a checkpoint with eval.py ckpt_path=..."
            )
    if OmegaConf.select(cfg, "data._target_", default="").endswith("MTPPDataModule") and str(
        OmegaConf.select(cfg, "data.source._target_", default="")
    ).endswith("SyntheticSource"):
        from mtpp.world import check_world_params

        world = OmegaConf.select(cfg, "world", default=None)
        check_world_params(OmegaConf.to_container(world, resolve=True) if world is not None else {})


def shared_size_errors(model, process) -> list[str]:
    """The sizes the model shares with the data, as one message per mismatch: `model` holds the model keys
    (lane_points, future_steps, raster_size, history_features, num_paths, map_encoder), `process` the
    data.process keys. conf/model/_mtpp.yaml interpolates all but lane_points and history_features."""
    from mtpp.data.batch import HISTORY_FEATURES, NUM_LANES  # torch, only when checking

    out = []
    points = process.get("points_ahead", 17) + 1
    if model.get("lane_points", points) != points:
        out.append(
            f"model.lane_points={model['lane_points']} but data.process.points_ahead="
            f"{process.get('points_ahead', 17)} gives {points} points per lane; make them agree"
        )
    steps = process.get("future_steps", 12)
    if model.get("future_steps", steps) != steps:
        out.append(
            f"model.future_steps={model['future_steps']} but data.process.future_steps={steps}; make them "
            f"agree (conf/model/_mtpp.yaml interpolates it)"
        )
    raster = process.get("raster_size", 64)
    if model.get("map_encoder") == "map" and raster <= 0:
        out.append("model=map needs a drivable-area raster: set data.process.raster_size > 0")
    if model.get("map_encoder") == "map" and model.get("raster_size", raster) != raster:
        out.append(
            f"model.raster_size={model['raster_size']} but data.process.raster_size={raster}; make them "
            f"agree (conf/model/_mtpp.yaml interpolates it)"
        )
    if model.get("history_features", HISTORY_FEATURES) != HISTORY_FEATURES:
        out.append(
            f"model.history_features={model['history_features']} but the data gives {HISTORY_FEATURES} "
            f"features per step (rel x, y, vx, vy, ax, ay)"
        )
    if model.get("map_encoder") == "lane" and model.get("num_paths", NUM_LANES) != NUM_LANES:
        out.append(
            f"model.num_paths={model['num_paths']} but model=lane predicts one path per candidate lane ({NUM_LANES})"
        )
    return out
