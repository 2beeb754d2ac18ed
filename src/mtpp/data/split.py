"""Scene-level splits: the paper's seeded 8:1:1, or the official nuScenes prediction-challenge split."""

from __future__ import annotations

import numpy as np

from mtpp.errors import ConfigError
from mtpp.rules import one_of

SPLITS = ("train", "val", "test")
DEFAULT_RATIOS = (0.8, 0.1, 0.1)  # train : val : test by scene, the paper's 8:1:1


def check_options(kind: str, ratios=DEFAULT_RATIOS, test=None, val=None) -> None:
    """ConfigError for a data.split setting that `kind` would silently ignore: ratios other than the default with
    kind=challenge, test/val scene names outside kind=scenes. (kind=scenes keeps the ratios an experiment sets
    for its random split, as mtpp.crossval's folds of experiment=real do.)"""
    if kind == "challenge" and ratios is not None and tuple(float(r) for r in ratios) != DEFAULT_RATIOS:
        raise ConfigError(
            f"data.split.ratios={list(ratios)} is ignored by data.split.kind=challenge, which uses the official "
            "scene lists; drop the ratios, or use data.split.kind=random"
        )
    if kind != "scenes" and (test or val is not None):
        key = "test" if test else "val"
        raise ConfigError(
            f"data.split.{key} is ignored by data.split.kind={kind}; use data.split.kind=scenes to name the scenes"
        )


def random_split(
    scene_names: list[str], ratios: tuple[float, float, float] = DEFAULT_RATIOS, seed: int = 0
) -> dict[str, list[str]]:
    """Shuffle scenes with `seed` and cut by `ratios`; each split gets >= 1 scene when there are >= 3."""
    if len(ratios) != 3 or min(ratios) < 0 or sum(ratios) <= 0:
        raise ConfigError(f"data.split.ratios must be three non-negative numbers, got {ratios}")
    names = sorted(set(scene_names))
    order = np.random.default_rng(seed).permutation(len(names))
    r = np.asarray(ratios, float) / sum(ratios)
    n = len(names)
    n_val = max(int(round(r[1] * n)), 1 if n >= 3 and r[1] > 0 else 0)
    n_test = max(int(round(r[2] * n)), 1 if n >= 3 and r[2] > 0 else 0)
    n_train = n - n_val - n_test
    cuts = {"train": order[:n_train], "val": order[n_train : n_train + n_val], "test": order[n_train + n_val :]}
    return {k: [names[i] for i in v] for k, v in cuts.items()}


def challenge_split(scene_names: list[str]) -> dict[str, list[str]]:
    """Official prediction-challenge scenes: train = 'train', val = 'train_val', test = 'val'."""
    from nuscenes.utils.splits import create_splits_scenes

    official = create_splits_scenes()
    train, val = official["train"], official["val"]
    lists = {"train": set(train[200:]), "val": set(train[:200]), "test": set(val)}
    present = set(scene_names)
    out = {k: sorted(present & v) for k, v in lists.items()}
    if not out["train"] or not out["test"]:
        raise ConfigError(
            "data.split.kind=challenge needs scenes with official nuScenes names in both the train and val lists; "
            f"found train={len(out['train'])}, test={len(out['test'])}"
        )
    return out


VALIDATIONS = one_of("train", "fewest")  # a named validation of kind=scenes (else a list of scene names)


def fold_validation(test: list[str], counts: dict[str, int], val: str) -> list[str] | str:
    """The validation of the fold that tests on `test`: "train" (the training scenes themselves), or "fewest": the
    other scene with samples that has the fewest of them (ties by name), held out so a plateau rule can stop on it
    while training keeps the most. `counts` is {scene: processed samples}."""
    if val == "train":
        return "train"
    if val != "fewest":
        raise ConfigError(f"data.split.val={val!r}: must be a list of scene names or {VALIDATIONS.span()}")
    others = [n for n, c in counts.items() if c > 0 and n not in test]
    if len(others) < 2:
        raise ConfigError(
            f"data.split.val=fewest holds out one of the scenes besides data.split.test={list(test)}, which needs "
            f">= 2 of them with samples (found {len(others)}); use data.split.val=train"
        )
    return [min(others, key=lambda n: (counts[n], n))]


def leave_one_scene_out(counts: dict[str, int], val: str = "train") -> list[dict[str, list[str]]]:
    """The folds of a leave-one-scene-out, for MTPP (mtpp.crossval) and Trajectron++ alike: each scene with samples
    is the test scene of one fold, whose validation is `fold_validation` and whose training scenes are all the others
    (a scene without samples trains every fold and tests none). {"train", "val", "test"} per fold, as scene_split
    gives it."""
    scenes = sorted(counts)
    tested = [n for n in scenes if counts[n] > 0]
    need = 3 if val == "fewest" else 2
    if len(tested) < need:
        raise ConfigError(
            f"leave-one-scene-out with data.split.val={val} needs >= {need} scenes with samples, found {counts}"
        )
    return [scene_split(scenes, [t], fold_validation([t], counts, val)) for t in tested]


def scene_split(
    scene_names: list[str], test: list[str], val: list[str] | str | None = None, counts: dict[str, int] | None = None
) -> dict[str, list[str]]:
    """Named scenes: `test` (and `val`) as listed, train = every other scene. `val="train"` validates on the
    training scenes themselves (no held-out validation: leave-one-scene-out on few scenes); `val="fewest"` holds
    out the other scene with the fewest samples (`counts`, fold_validation)."""
    present = sorted(set(scene_names))
    test = [str(x) for x in test or []]
    if isinstance(val, str):  # a named validation: train, or fewest (resolved to its scene)
        val = fold_validation(test, counts if counts is not None else dict.fromkeys(present, 1), val)
    reuse = val == "train"
    val = [] if reuse or val is None else [str(x) for x in val]
    for key, names in (("test", test), ("val", val)):
        missing = [n for n in names if n not in present]
        if missing:
            raise ConfigError(
                f"data.split.{key}: no scene named {missing[0]!r} in the data "
                f"(scenes: {', '.join(present[:5])}{', ...' if len(present) > 5 else ''})"
            )
    if set(test) & set(val):
        raise ConfigError(f"data.split.val and data.split.test share scenes: {sorted(set(test) & set(val))}")
    train = [n for n in present if n not in test and n not in val]
    return {"train": train, "val": list(train) if reuse else sorted(val), "test": sorted(test)}


KINDS = one_of("random", "challenge", "scenes")  # data.split.kind


def make_split(
    kind: str,
    scene_names: list[str],
    ratios=DEFAULT_RATIOS,
    seed: int = 0,
    test: list[str] | None = None,
    val: list[str] | str | None = None,
    counts: dict[str, int] | None = None,
) -> dict[str, list[str]]:
    """Scene names per split; `counts` ({scene: processed samples}) serves kind=scenes val=fewest."""
    check_options(kind, ratios, test, val)
    if kind == "random":
        return random_split(scene_names, tuple(ratios), seed)
    if kind == "challenge":
        return challenge_split(scene_names)
    if kind == "scenes":
        val = val if isinstance(val, str) or val is None else list(val)
        return scene_split(scene_names, list(test or []), val, counts)
    raise ConfigError(f"data.split.kind={kind!r}: must be {KINDS.span()}")
