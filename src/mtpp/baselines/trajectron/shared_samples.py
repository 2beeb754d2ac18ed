"""The samples Trajectron++ shares with MTPP: the (scene, instance, keyframe) keys, targets and scenes per split.

The data config is composed by Hydra from the same overrides `train.py` / `eval.py` / `mtpp.compare` take
(`experiment=quick`, `data=scenarionet data.dataroot=...`, ...), and the keys come from the same processed cache
and split (`MTPPDataModule`), so Trajectron++ trains on exactly MTPP's training samples and predicts exactly the
samples `mtpp.compare` scores. Targets are the cache's futures in world coordinates (raw annotations by default,
`data.process.target`), the same MTPP learns and is scored on; inputs are made by the same `input_positions`.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

from mtpp.data.split import leave_one_scene_out as scene_folds
from mtpp.domain import Scene
from mtpp.errors import ConfigError, DataError

log = logging.getLogger(__name__)

Key = tuple[str, str, int]  # (scene name, instance id, current keyframe)


@dataclass
class SplitSamples:
    keys: list[Key]  # (N,) sample keys in cache order
    future: np.ndarray  # (N, T, 2) float64 world-coordinate targets

    def __len__(self) -> int:
        return len(self.keys)

    def subset(self, scenes: set[str]) -> SplitSamples:
        keep = [i for i, k in enumerate(self.keys) if k[0] in scenes]
        return SplitSamples([self.keys[i] for i in keep], self.future[keep])

    def scene_names(self) -> list[str]:
        return sorted({k[0] for k in self.keys})


@dataclass
class SampleSet:
    """MTPP's samples per split, the scenes holding them and how their inputs are made."""

    splits: dict[str, SplitSamples]
    scenes: dict[str, Scene]
    smoothing: str = "filter"  # data.process.smoothing of the inputs
    smoothing_kwargs: dict = field(default_factory=dict)
    history_steps: int = 4  # data.process.history_steps (2 s)
    future_steps: int = 12  # data.process.future_steps (6 s)
    choices: dict = field(default_factory=dict)  # choice/smoothing, choice/target, choice/leaks_future
    overrides: list[str] = field(default_factory=list)

    def scenes_of(self, samples: SplitSamples) -> list[Scene]:
        return [self.scenes[n] for n in samples.scene_names()]


def compose_data(overrides: list[str]):
    """The `data` node of conf/train.yaml composed with `overrides` (Hydra), with the top-level keys it uses."""
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra
    from hydra.errors import HydraException

    from mtpp.cli import CONF_DIR

    if GlobalHydra.instance().is_initialized():
        GlobalHydra.instance().clear()
    try:
        with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
            cfg = compose("train", overrides=list(overrides))
    except HydraException as e:
        raise ConfigError(f"data overrides {list(overrides)}: {' '.join(str(e).split())}") from e
    return cfg


def load_samples(overrides: list[str], splits: tuple[str, ...] = ("train", "val", "test")) -> SampleSet:
    """Process (or reuse) the cache of the composed data config and return its samples per split."""
    from hydra.utils import instantiate

    from mtpp.predictions import ground_truth_world, sample_keys

    cfg = compose_data(overrides)
    dm = instantiate(cfg.data)
    dm.prepare_data()
    dm.setup("test")
    out: dict[str, SplitSamples] = {}
    for split in splits:
        rows = np.asarray(dm.rows[split])
        out[split] = SplitSamples(sample_keys(dm.cache, rows), ground_truth_world(dm.cache, rows))
    wanted = {k[0] for s in out.values() for k in s.keys}
    scenes = {}
    if wanted:
        source = instantiate(dm.source_cfg)
        for scene in source.scenes():
            if scene.name in wanted:
                scenes[scene.name] = scene
    lost = wanted - set(scenes)
    if lost:
        raise DataError(f"the source of the cache {dm.cache_folder} no longer yields scene(s) {sorted(lost)[:3]}")
    p = dm.process
    log.info("MTPP samples per split: %s (%d scenes)", {k: len(v) for k, v in out.items()}, len(scenes))
    return SampleSet(
        out,
        scenes,
        p.smoothing,
        dict(p.smoothing_kwargs),
        p.history_steps,
        p.future_steps,
        dict(dm.evaluation_choices),
        list(overrides),
    )


def leave_one_scene_out(samples: SplitSamples) -> list[tuple[str, str, list[str]]]:
    """Folds over the scenes of `samples`: (test scene, val scene, train scenes), from the fold definition MTPP's
    cross-validation uses (mtpp.data.split.leave_one_scene_out) with its held-out validation, data.split.val=fewest:
    the other scene with the fewest samples stops the plateau, so training keeps the most; a fold never sees its
    test scene."""
    count = dict.fromkeys(samples.scene_names(), 0)
    for k in samples.keys:
        count[k[0]] += 1
    try:
        folds = scene_folds(count, val="fewest")
    except ConfigError as e:
        raise DataError(str(e)) from None
    return [(f["test"][0], f["val"][0], f["train"]) for f in folds]
