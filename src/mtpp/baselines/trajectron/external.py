"""Predictions files: writing ours, and importing Trajectron++ predictions made elsewhere.

Our format (what `mtpp.compare` scores), one `.npz` with N samples and K modes:
    scene     (N,)        str    scene name, e.g. "scene-0103"
    instance  (N,)        str    our track id (the nuScenes instance token)
    keyframe  (N,)        int    index of the current keyframe t in the scene's keyframe timeline
    paths     (N, K, T, 2) float64 WORLD coordinates (m) of keyframes t+1 .. t+T (T = 12 for 6 s)
    probs     (N, K)      float  mode probabilities (ones for a single most-likely path)

`load_external_predictions(path)` reads that npz (a `(N, T, 2)` `paths` is taken as K = 1, missing
`probs` as uniform), or a JSON file, which is either a list of records or {"predictions": [records]}, with
    {"scene": "scene-0103", "instance": "<token>", "keyframe": 7,
     "path": [[x, y], ... T points]}               # one mode, or
     "paths": [[[x, y], ...], ...], "probs": [...]} # K modes (probs optional)
All records need the same T and K. Every failure is one `DataError` line naming the file and key/record.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from mtpp.domain import NUSC_DT
from mtpp.errors import DataError
from mtpp.predictions import check_predictions

KEYS = ("scene", "instance", "keyframe", "paths", "probs")


def write_predictions(path: str | os.PathLike, scene, instance, keyframe, paths, probs=None) -> Path:
    """Write our predictions npz (validated the same way as it is loaded)."""
    paths = np.asarray(paths, dtype=np.float64)
    if paths.ndim == 3:
        paths = paths[:, None]
    if probs is None:
        probs = np.ones(paths.shape[:2]) / paths.shape[1]
    arrays = {
        "scene": np.asarray(scene, dtype=str),
        "instance": np.asarray(instance, dtype=str),
        "keyframe": np.asarray(keyframe, dtype=np.int64),
        "paths": paths,
        "probs": np.asarray(probs, dtype=np.float64),
    }
    out = Path(path)
    validate_predictions(arrays, str(out))
    out.parent.mkdir(parents=True, exist_ok=True)
    with open(out, "wb") as f:  # a file object keeps np.savez from appending ".npz"
        np.savez(f, **arrays, dt=np.asarray(NUSC_DT))  # s per step: the file states its horizon
    return out


def validate_predictions(arrays: dict, where: str, expected_steps: int | None = None) -> dict:
    """Imported arrays as ours: a (N, T, 2) `paths` taken as K = 1 and missing `probs` as uniform, then checked by
    `mtpp.predictions.check_predictions` (the one check of every reader); returns scene/instance str, keyframe
    int64 and paths/probs float64."""
    for k in ("scene", "instance", "keyframe", "paths"):
        if k not in arrays:
            raise DataError(f"{where}: missing key {k!r} (need {', '.join(KEYS[:4])}; probs optional)")
    out = dict(arrays)
    paths = np.asarray(arrays["paths"])
    if paths.ndim == 3:
        out["paths"] = paths = paths[:, None]
    if arrays.get("probs") is None:
        out["probs"] = np.full(paths.shape[:2], 1.0 / max(paths.shape[1], 1)) if paths.ndim >= 2 else np.ones(0)
    elif np.ndim(arrays["probs"]) == 1 and paths.ndim == 4 and paths.shape[1] == 1:
        out["probs"] = np.asarray(arrays["probs"])[:, None]
    check_predictions(out, where, expected_steps)
    return {
        "scene": np.asarray(out["scene"]).astype(str),
        "instance": np.asarray(out["instance"]).astype(str),
        "keyframe": np.asarray(out["keyframe"]).astype(np.int64),
        "paths": paths.astype(np.float64),
        "probs": np.asarray(out["probs"], np.float64),
    }


def _json_records(path: Path) -> list:
    try:
        doc = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError) as e:
        raise DataError(f"{path}: cannot read ({type(e).__name__}: {e})") from e
    except json.JSONDecodeError as e:
        raise DataError(f"{path}: invalid JSON ({e})") from e
    if isinstance(doc, dict):
        if "predictions" not in doc:
            raise DataError(f"{path}: a JSON object needs a 'predictions' list")
        doc = doc["predictions"]
    if not isinstance(doc, list):
        raise DataError(f"{path}: 'predictions' must be a list of records, got {type(doc).__name__}")
    return doc


def _from_json(path: Path) -> dict:
    rows = {k: [] for k in KEYS}
    has_probs = None
    for i, rec in enumerate(_json_records(path)):
        if not isinstance(rec, dict):
            raise DataError(f"{path}: record {i} is not an object")
        for k in ("scene", "instance", "keyframe"):
            if k not in rec:
                raise DataError(f"{path}: record {i} has no key {k!r}")
        if ("path" in rec) == ("paths" in rec):
            raise DataError(f"{path}: record {i} needs exactly one of 'path' (T, 2) or 'paths' (K, T, 2)")
        try:
            p = np.asarray(rec["path"] if "path" in rec else rec["paths"], dtype=np.float64)
        except (TypeError, ValueError) as e:
            raise DataError(
                f"{path}: record {i} key {'path' if 'path' in rec else 'paths'!r} is not a numeric array ({e})"
            ) from e
        if "path" in rec:
            p = p[None]
        if p.ndim != 3 or p.shape[-1] != 2:
            raise DataError(
                f"{path}: record {i} key {'path' if 'path' in rec else 'paths'!r} has shape "
                f"{p.shape[1:] if 'path' in rec else p.shape}, expected (T, 2) / (K, T, 2)"
            )
        if rows["paths"] and p.shape != rows["paths"][0].shape:
            raise DataError(f"{path}: record {i} has paths of shape {p.shape}, record 0 has {rows['paths'][0].shape}")
        if not isinstance(rec["keyframe"], int) or isinstance(rec["keyframe"], bool):
            raise DataError(f"{path}: record {i} key 'keyframe' must be an integer, got {rec['keyframe']!r}")
        if has_probs is None:
            has_probs = "probs" in rec
        elif has_probs != ("probs" in rec):
            raise DataError(f"{path}: record {i} {'has' if 'probs' in rec else 'lacks'} 'probs' unlike record 0")
        rows["scene"].append(str(rec["scene"]))
        rows["instance"].append(str(rec["instance"]))
        rows["keyframe"].append(rec["keyframe"])
        rows["paths"].append(p)
        if has_probs:
            try:
                rows["probs"].append(np.asarray(rec["probs"], dtype=np.float64).reshape(p.shape[0]))
            except (TypeError, ValueError) as e:
                raise DataError(f"{path}: record {i} key 'probs' must hold {p.shape[0]} numbers ({e})") from e
    if not rows["paths"]:
        raise DataError(f"{path}: no prediction records")
    return {
        "scene": np.asarray(rows["scene"], dtype=str),
        "instance": np.asarray(rows["instance"], dtype=str),
        "keyframe": np.asarray(rows["keyframe"], dtype=np.int64),
        "paths": np.stack(rows["paths"]),
        "probs": np.stack(rows["probs"]) if has_probs else None,
    }


def load_external_predictions(path: str | os.PathLike, expected_steps: int | None = None) -> dict[str, np.ndarray]:
    """Predictions made elsewhere (npz or JSON, see the module docstring) as our arrays:
    scene (N,) str, instance (N,) str, keyframe (N,) int64, paths (N, K, T, 2) float64 world, probs (N, K)."""
    p = Path(path)
    if not p.is_file():
        raise DataError(f"{p}: predictions file does not exist")
    if p.suffix.lower() == ".json":
        arrays = _from_json(p)
    else:
        try:
            with np.load(p, allow_pickle=False) as z:
                arrays = {k: z[k] for k in z.files}
        except ValueError as e:  # object arrays (pickled) or a malformed npz
            raise DataError(f"{p}: cannot read as npz without pickles ({e})") from e
        except Exception as e:  # zipfile.BadZipFile, OSError, EOFError ...
            raise DataError(f"{p}: not a readable .npz ({type(e).__name__}: {e})") from e
    return validate_predictions(arrays, str(p), expected_steps)
