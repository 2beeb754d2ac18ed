"""Export predictions (eval.py's predictions.npz, world coordinates) as a nuScenes prediction-challenge
submission: a JSON list of serialized devkit `Prediction(instance, sample, prediction (K, 12, 2), probabilities)`.

    mtpp-export-challenge predictions.npz --dataroot /data/nuscenes --version v1.0-trainval --out submission.json
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from mtpp.errors import DataError
from mtpp.fsutil import atomic_write
from mtpp.predictions import check_predictions, load_predictions

log = logging.getLogger("mtpp.export_challenge")

CHALLENGE_STEPS = 12  # 6 s at 2 Hz
MAX_MODES = 25  # nuscenes.eval.prediction.data_classes.MAX_NUMBER_OF_MODES


def sample_token_lookup(nusc) -> dict[tuple[str, int], str]:
    """(scene name, keyframe index) -> sample token, from a devkit `NuScenes` (or a `PredictHelper`); DataError
    for a scene name used twice (a prediction's scene would be ambiguous)."""
    nusc = getattr(nusc, "data", nusc)  # PredictHelper keeps the NuScenes as .data
    lookup, seen = {}, set()
    for scene in nusc.scene:
        if scene["name"] in seen:
            where = Path(getattr(nusc, "dataroot", ".")) / getattr(nusc, "version", "") / "scene.json"
            raise DataError(
                f"{where}: two scenes are named {scene['name']!r}, so a prediction's (scene, keyframe) does not "
                "say which scene's sample it is"
            )
        seen.add(scene["name"])
        tok, k = scene["first_sample_token"], 0
        while tok:
            lookup[(scene["name"], k)] = tok
            tok = nusc.get("sample", tok)["next"]
            k += 1
    return lookup


def load_lookup(dataroot: str | os.PathLike, version: str = "v1.0-trainval") -> dict[tuple[str, int], str]:
    """`sample_token_lookup` of the nuScenes tables at dataroot/version."""
    from nuscenes import NuScenes  # deferred, the devkit import is slow

    if not (Path(dataroot) / version).is_dir():
        raise DataError(f"{Path(dataroot) / version}: nuScenes version folder does not exist")
    return sample_token_lookup(NuScenes(version=version, dataroot=str(dataroot), verbose=False))


def to_challenge_records(
    predictions: Mapping[str, np.ndarray], lookup, steps: int = CHALLENGE_STEPS, name: str = "predictions"
) -> list[dict]:
    """Serialized devkit Predictions, one per sample.

    Args:
        predictions: {scene, instance, keyframe (N,), paths (N, K, T >= steps, 2) world m, probs (N, K)}.
        lookup: {(scene name, keyframe): sample token}, or a `NuScenes` / `PredictHelper` to build it from.
        steps: future steps kept (12 = the challenge's 6 s at 2 Hz).
        name: what the errors call the predictions (the file).

    Modes are written most probable first; at most 25 are allowed (the devkit's limit).
    """
    from nuscenes.eval.prediction.data_classes import Prediction

    if not isinstance(lookup, Mapping):
        lookup = sample_token_lookup(lookup)
    check_predictions(predictions, name)
    if len(predictions["paths"]) == 0:
        raise DataError(f"{name}: no sample to submit (an empty submission)")
    paths = np.asarray(predictions["paths"], np.float64)
    probs = np.asarray(predictions["probs"], np.float64)
    if paths.shape[2] < steps:
        raise DataError(f"{name}: paths have {paths.shape[2]} steps, the challenge needs {steps} (6 s at 2 Hz)")
    if paths.shape[1] > MAX_MODES:
        raise DataError(f"{name}: {paths.shape[1]} modes per sample; the challenge allows at most {MAX_MODES}")
    order = np.argsort(-probs, axis=1, kind="stable")  # (N, K) most probable first
    records = []
    for i, (scene, inst, kf) in enumerate(zip(predictions["scene"], predictions["instance"], predictions["keyframe"])):
        token = lookup.get((str(scene), int(kf)))
        if token is None:
            raise DataError(
                f"{name}: no sample for scene {scene!r} keyframe {int(kf)} in the nuScenes tables "
                "(predictions from another dataset or version?)"
            )
        o = order[i]
        records.append(Prediction(str(inst), token, paths[i, o, :steps], probs[i, o]).serialize())
    return records


def write_records(records: list[dict], path: str | os.PathLike) -> Path:
    """Write the submission JSON atomically (strict JSON: no NaN or Infinity)."""
    return atomic_write(path, lambda f: json.dump(records, f, allow_nan=False))


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("predictions", help="predictions.npz written by mtpp-eval (world coordinates)")
    p.add_argument("--dataroot", required=True, help="the nuScenes folder the predictions were made on")
    p.add_argument("--version", default="v1.0-trainval", help="nuScenes version (default v1.0-trainval)")
    p.add_argument("--out", default=None, help="output JSON (default: next to the predictions, challenge.json)")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    try:
        pred = load_predictions(args.predictions)
        records = to_challenge_records(pred, load_lookup(args.dataroot, args.version), name=args.predictions)
    except DataError as e:
        print(f"mtpp: error: {e}", file=sys.stderr)
        sys.exit(2)
    out = write_records(records, args.out or Path(args.predictions).with_name("challenge.json"))
    log.info("wrote %d predictions to %s", len(records), out)


if __name__ == "__main__":
    main()
