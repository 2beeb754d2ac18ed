"""Find finished runs (metrics.json + .hydra/) under some roots and key them by what was trained.

A run's key is its *setting* (data source, experiment, debug mode, epochs, sample caps: what makes numbers
comparable) plus the *variant* fields the tables vary (model, decoding, alpha, rotation, upsampling, ...).
Values come from `<run>/.hydra/config.yaml` and `hydra.yaml` (runtime choices); metrics.json's `choice/*`
keys are the fallback for runs without a .hydra folder. Runs with the same key are averaged (seeds); each run's
`seed` is kept, so a table can show how many seeds a row has and how far they spread.
"""

from __future__ import annotations

import json
import logging
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from omegaconf import OmegaConf

log = logging.getLogger(__name__)

# variant field -> its path in the composed train config
VARIANT_PATHS: dict[str, tuple[str, ...]] = {
    "model": ("model", "map_encoder"),  # none | map | lane (= the model group's name)
    "decoding": ("model", "decoding"),  # ar | nar
    "alpha": ("model", "alpha"),  # MSE weight in the loss
    "mse_scale": ("model", "mse_scale"),  # m^2 the loss's MSE is divided by (1: the paper's; 100: normalised)
    "rotation": ("data", "rotation"),  # rotation augmentation on/off
    "turn_upsampling": ("data", "turn_upsampling"),  # turning samples drawn this many times as often
    "frame": ("data", "process", "frame"),  # translation | heading
    "extension": ("data", "process", "extension"),  # geometric | graph
}
# setting field -> its path in the config; the data source, experiment and debug come from the choices
SETTING_PATHS: dict[str, tuple[str, ...]] = {
    "epochs": ("trainer", "max_epochs"),
    "max_train_samples": ("data", "max_train_samples"),
    "split": ("data", "split", "kind"),  # random (8:1:1) | challenge: different test samples
    "smoothing": ("data", "process", "smoothing"),  # filter | none | track (leaks the future)
    "target": ("data", "process", "target"),  # raw | smoothed
}
# The values a label leaves out because they are the honest defaults.
SETTING_DEFAULTS = {"split": "random", "smoothing": "filter", "target": "raw"}
# Used when the real config cannot be composed (the values of conf/ at the time of writing).
FALLBACK_DEFAULTS = {
    "alpha": 0.5,
    "mse_scale": 1.0,
    "rotation": True,
    "turn_upsampling": 6,
    "frame": "translation",
    "extension": "geometric",
}


@dataclass(frozen=True)
class Setting:
    """What must agree for two runs' numbers to be comparable."""

    data: str = "synthetic"
    experiment: str | None = None
    debug: str | None = None
    epochs: int | None = None
    max_train_samples: int | None = None
    split: str | None = None
    smoothing: str | None = None
    target: str | None = None

    @property
    def label(self) -> str:
        parts = [self.data] + [p for p in (self.experiment, self.debug) if p]
        if self.epochs is not None:
            parts.append(f"{self.epochs} ep")
        for k, honest in SETTING_DEFAULTS.items():
            v = getattr(self, k)
            if v is not None and str(v) != honest:
                parts.append(
                    f"{k}={v}" + (" LEAKS THE FUTURE" if k == "smoothing" and str(v) in ("track", "True") else "")
                )
        return f"ours ({', '.join(parts)})"


@dataclass
class RunGroup:
    """Every run of one (setting, variant), with the mean of their metrics."""

    setting: Setting
    variant: dict
    paths: list[Path] = field(default_factory=list)
    metrics: dict[str, float] = field(default_factory=dict)  # mean over the runs
    seeds: list = field(default_factory=list)  # each run's `seed` (None: not in its config), as `paths`
    runs: list[dict[str, float]] = field(default_factory=list)  # each run's metrics, as `paths`

    @property
    def n_seeds(self) -> int:
        return len(set(self.seeds))

    def spread(self, key: str) -> float | None:
        """Half the range (max - min) / 2 over the seeds of metric `key` (runs of one seed averaged first);
        None with fewer than two seeds carrying it."""
        per_seed: dict = defaultdict(list)
        for seed, m in zip(self.seeds, self.runs):
            if key in m:
                per_seed[seed].append(m[key])
        if len(per_seed) < 2:
            return None
        means = [float(np.mean(v)) for v in per_seed.values()]
        return (max(means) - min(means)) / 2


def _get(cfg: dict, path: tuple[str, ...]):
    for k in path:
        if not isinstance(cfg, dict) or k not in cfg:
            return None
        cfg = cfg[k]
    return cfg


def _norm(v):
    """Comparable plain value: floats rounded (0.30000000000000004 == 0.3), bool kept, None kept."""
    if isinstance(v, float):
        return round(v, 6)
    return v


def key_of(config: dict, choices: dict) -> tuple[Setting, dict]:
    """(setting, variant) of a run from its plain config and its runtime group choices."""
    variant = {k: _norm(_get(config, p)) for k, p in VARIANT_PATHS.items()}
    if variant["model"] is None:
        variant["model"] = choices.get("model")
    if variant["decoding"] is None:
        variant["decoding"] = choices.get("decoding")
    if variant["mse_scale"] is None:  # configs before the key: the MSE was not scaled
        variant["mse_scale"] = 1.0
    s = {k: _get(config, p) for k, p in SETTING_PATHS.items()}
    for k in SETTING_DEFAULTS:  # runs without the key in their config: metrics.json's choice/*, else the default
        if s[k] is None:
            s[k] = choices.get(k, SETTING_DEFAULTS[k])
    if s["smoothing"] is True:  # configs before causal inputs: `smoothing: true` smoothed whole tracks
        s["smoothing"] = "track"
    if s["smoothing"] is False:
        s["smoothing"] = "none"
    setting = Setting(
        data=str(choices.get("data") or "synthetic"),
        experiment=choices.get("experiment") or None,
        debug=choices.get("debug") or None,
        epochs=s["epochs"],
        max_train_samples=s["max_train_samples"],
        split=str(s["split"]),
        smoothing=str(s["smoothing"]),
        target=str(s["target"]),
    )
    return setting, variant


def default_variant() -> dict:
    """The variant values of conf/train.yaml as composed now (model/decoding excluded)."""
    try:
        from hydra import compose, initialize_config_dir

        from mtpp.cli import CONF_DIR

        with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
            cfg = OmegaConf.to_container(compose("train"), resolve=False)
        out = {k: _norm(_get(cfg, p)) for k, p in VARIANT_PATHS.items() if k not in ("model", "decoding")}
        return {k: (FALLBACK_DEFAULTS[k] if v is None else v) for k, v in out.items()}
    except Exception as e:  # noqa: BLE001 - a report must still build from a foreign checkout
        log.warning("could not compose conf/train.yaml (%s); using built-in defaults", e)
        return dict(FALLBACK_DEFAULTS)


def _yaml(path: Path) -> dict:
    return OmegaConf.to_container(OmegaConf.load(path), resolve=False) if path.is_file() else {}


def read_run(folder: Path) -> tuple[Setting, dict, dict[str, float], object] | None:
    """(setting, variant, numeric metrics, seed) of a training run folder, or None if it is not one."""
    try:
        raw = json.loads((folder / "metrics.json").read_text())
    except (OSError, json.JSONDecodeError) as e:
        log.warning("skipping %s: unreadable metrics.json (%s)", folder, e)
        return None
    if "choice/method" in raw or not any(k.startswith("test/") for k in raw):
        return None  # eval.py output, or a run that was not tested
    config = _yaml(folder / ".hydra" / "config.yaml")
    choices = _get(_yaml(folder / ".hydra" / "hydra.yaml"), ("hydra", "runtime", "choices")) or {}
    choices = {**{k.split("/", 1)[1]: v for k, v in raw.items() if k.startswith("choice/")}, **choices}
    setting, variant = key_of(config, choices)
    metrics = {k: float(v) for k, v in raw.items() if isinstance(v, (int, float)) and not isinstance(v, bool)}
    return setting, variant, metrics, config.get("seed")


def freeze(variant: dict) -> tuple:
    return tuple(sorted(variant.items()))


def scan_runs(roots: list[Path]) -> list[RunGroup]:
    """Every training run under `roots`, grouped by (setting, variant), metrics averaged per group."""
    found: dict[tuple, RunGroup] = {}
    values: dict[tuple, dict[str, list[float]]] = defaultdict(lambda: defaultdict(list))
    for root in roots:
        for mfile in sorted(Path(root).rglob("metrics.json")):
            res = read_run(mfile.parent)
            if res is None:
                continue
            setting, variant, metrics, seed = res
            key = (setting, freeze(variant))
            group = found.setdefault(key, RunGroup(setting, variant))
            group.paths.append(mfile.parent)
            group.seeds.append(seed)
            group.runs.append(metrics)
            for k, v in metrics.items():
                values[key][k].append(v)
    for key, group in found.items():
        group.metrics = {k: float(np.mean(v)) for k, v in values[key].items()}
    return list(found.values())


@dataclass
class Comparison:
    """One compare.json of mtpp.compare: methods scored on the same matched samples."""

    path: Path
    data: str
    debug: str | None
    split: str
    methods: dict[str, dict[str, float]]
    sources: dict[str, str] = field(default_factory=dict)  # method -> predictions file (or baseline:<name>)

    @property
    def samples(self) -> int:
        return int(next(iter(self.methods.values())).get(f"{self.split}/samples", 0)) if self.methods else 0


def scan_comparisons(roots: list[Path]) -> list[Comparison]:
    out = []
    for root in roots:
        for f in sorted(Path(root).rglob("compare.json")):
            try:
                raw = json.loads(f.read_text())
            except (OSError, json.JSONDecodeError) as e:
                log.warning("skipping %s (%s)", f, e)
                continue
            choices = _get(_yaml(f.parent / ".hydra" / "hydra.yaml"), ("hydra", "runtime", "choices")) or {}
            out.append(
                Comparison(
                    f,
                    str(choices.get("data") or "synthetic"),
                    choices.get("debug") or None,
                    str(raw.get("split", "test")),
                    raw.get("methods", {}),
                    raw.get("sources", {}),
                )
            )
    return out


def budget(group: RunGroup) -> str | None:
    """The training budget of a group's first run, from its .hydra/config.yaml: samples, epochs, network size
    (the parts its config has); None without a config."""
    cfg = _yaml(group.paths[0] / ".hydra" / "config.yaml") if group.paths else {}
    if not cfg:
        return None
    samples = _get(cfg, ("data", "max_train_samples"))
    epochs = _get(cfg, ("trainer", "max_epochs"))
    width, enc, dec = (_get(cfg, ("model", k)) for k in ("d_model", "encoder_layers", "decoder_layers"))
    parts = [f"{'all' if samples is None else samples} training samples (data.max_train_samples)"]
    parts += [f"{epochs} epochs"] if epochs is not None else []
    parts += [f"d_model {width}"] if width is not None else []
    parts += [f"{enc} encoder + {dec} decoder layers"] if enc is not None and dec is not None else []
    return ", ".join(parts)
