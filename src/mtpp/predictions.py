"""Prediction files and their rows: one place for the sample keys, the frame -> world conversion, saving and
loading (with checks) and the physics baselines' predictions; eval, compare, the figures and the challenge
export all go through it.

A predictions dict (and eval.py's `predictions.npz`) holds, for N samples with K paths of T steps:

    scene (N,) str, instance (N,) str, keyframe (N,) int   the sample key, as SampleCache.sample_id
    paths (N, K, T, 2) float world m                         probs (N, K) float, 0 = the path does not exist
    dt () float, optional                                    s per step: the file states its horizon, T * dt
                                                             (saved files say 0.5; a file without it is 2 Hz)
Every reader checks a file with `check_predictions`.
"""

from __future__ import annotations

import os
import zipfile
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from mtpp.data.samples import frame_to_world
from mtpp.domain import NUSC_DT
from mtpp.errors import DataError
from mtpp.fsutil import atomic_write

PRED_KEYS = ("scene", "instance", "keyframe", "paths", "probs")
Key = tuple[str, str, int]  # (scene name, instance id, keyframe index)
Pred = tuple[np.ndarray, np.ndarray]  # one sample's world paths (K, T, 2) and probabilities (K,)
CENTIMETRE = 0.01  # m, the coarsest spacing a paths dtype may have at the file's coordinates


def sample_keys(cache, rows) -> list[Key]:
    """The (scene, instance, keyframe) key of each cache row (SampleCache.sample_id)."""
    return [cache.sample_id(int(r)) for r in np.asarray(rows)]


def to_world(cache, rows, points: np.ndarray) -> np.ndarray:
    """(N, ..., 2) frame points of cache rows `rows` (N,) in world coordinates, float64."""
    a, rows = cache.arrays, np.asarray(rows)
    return frame_to_world(points, np.asarray(a["origin"][rows]), np.asarray(a["rotation"][rows]))


def ground_truth_world(cache, rows) -> np.ndarray:
    """(N, T, 2) float64 world-coordinate futures of cache rows `rows`."""
    return to_world(cache, rows, np.asarray(cache.arrays["future"][np.asarray(rows)]))


def predictions_of(
    cache, rows, paths: np.ndarray, probs: np.ndarray | None = None, *, frame: bool = False
) -> dict[str, np.ndarray]:
    """The predictions dict of cache rows `rows` (N,): `paths` (N, K, T, 2) world m (frame m with frame=True,
    converted here), `probs` (N, K) (default: 1 for every path)."""
    keys = sample_keys(cache, rows)
    world = to_world(cache, rows, paths) if frame else np.asarray(paths, np.float64)
    pred = {
        "scene": np.array([k[0] for k in keys], dtype=str),
        "instance": np.array([k[1] for k in keys], dtype=str),
        "keyframe": np.array([k[2] for k in keys], dtype=np.int64),
        "paths": world,
        "probs": np.ones(world.shape[:2]) if probs is None else np.asarray(probs, np.float64),
    }
    check_predictions(pred, "predictions")
    return pred


def concat(parts: list[Mapping[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """Predictions dicts of disjoint samples as one."""
    return {k: np.concatenate([np.asarray(p[k]) for p in parts]) for k in PRED_KEYS}


def check_predictions(pred: Mapping[str, np.ndarray], name: str, steps: int | None = None) -> None:
    """DataError naming `name` (and the record) unless `pred` is a predictions dict as above: every key, one entry
    per sample, integer keyframes >= 0, finite paths in a dtype that keeps centimetres at their coordinates,
    finite probabilities >= 0 with a positive sum per sample, no sample twice, an optional `dt` (s per step) of
    0.5 s, and `steps` steps per path when given. The one check of every reader: eval, compare, the figures,
    the challenge export and the Trajectron++ import."""
    missing = [k for k in PRED_KEYS if k not in pred]
    if missing:
        raise DataError(f"{name}: predictions lack arrays {missing} (has {sorted(pred)})")
    paths, probs = np.asarray(pred["paths"]), np.asarray(pred["probs"])
    if (
        paths.ndim != 4
        or paths.shape[-1] != 2
        or min(paths.shape[1:3], default=0) < 1
        or probs.shape != paths.shape[:2]
    ):
        raise DataError(
            f"{name}: expected 'paths' (N, K, T, 2) and 'probs' (N, K), got {paths.shape} and {probs.shape}"
        )
    n, _, t = paths.shape[:3]
    for k in ("scene", "instance", "keyframe"):
        if np.shape(pred[k]) != (n,):
            raise DataError(f"{name}: key {k!r} must have shape ({n},) like paths, got {np.shape(pred[k])}")
    if steps is not None and t != steps:
        raise DataError(f"{name}: key 'paths' has {t} steps per path, expected {steps}")
    if "dt" in pred:
        dt = np.asarray(pred["dt"]).reshape(-1)
        if dt.dtype.kind not in "fiu" or dt.size != 1 or not np.isclose(dt[0], NUSC_DT):
            raise DataError(
                f"{name}: key 'dt' says {dt.tolist()[:3]} s per step, the metrics score {NUSC_DT} s steps "
                f"(2 Hz: {t} steps = {t * NUSC_DT:g} s); resample the paths"
            )
    kf = np.asarray(pred["keyframe"])
    if kf.dtype.kind not in "iu" and not (
        kf.dtype.kind == "f" and np.isfinite(kf).all() and (kf == np.round(kf)).all()
    ):
        raise DataError(f"{name}: key 'keyframe' must hold integers, got dtype {kf.dtype}")
    if (kf < 0).any():
        raise DataError(f"{name}: key 'keyframe' is negative at record {int(np.flatnonzero(kf < 0)[0])}")
    keys = list(
        zip(np.asarray(pred["scene"]).tolist(), np.asarray(pred["instance"]).tolist(), kf.astype(np.int64).tolist())
    )
    for key, dtype, arr in (("paths", paths.dtype, paths), ("probs", probs.dtype, probs)):
        if dtype.kind not in "fiu":
            raise DataError(f"{name}: key {key!r} must be numeric, got dtype {dtype}")
        bad = np.flatnonzero(~np.isfinite(arr).all(axis=tuple(range(1, arr.ndim))))
        if len(bad):
            raise DataError(f"{name}: key {key!r} has non-finite values at record {int(bad[0])} {keys[bad[0]]}")
    if paths.size:
        top = float(np.abs(paths).max())
        step = 1.0 if paths.dtype.kind in "iu" else float(np.spacing(paths.dtype.type(top)))
        if not step <= CENTIMETRE:
            raise DataError(
                f"{name}: key 'paths' is {paths.dtype}, which keeps only {step:.2g} m at its coordinates (up to "
                f"{top:.0f} m); write world paths as float64"
            )
    neg = np.flatnonzero((probs < 0).any(1))
    if len(neg):
        raise DataError(f"{name}: key 'probs' is negative at record {int(neg[0])} {keys[neg[0]]}")
    none = np.flatnonzero(probs.sum(1) <= 0)
    if len(none):
        raise DataError(f"{name}: record {int(none[0])} {keys[none[0]]} has no path with probability > 0 (key 'probs')")
    seen: dict[Key, int] = {}
    for i, key in enumerate(keys):
        if key in seen:
            raise DataError(f"{name}: duplicate sample {key} at records {seen[key]} and {i}")
        seen[key] = i


def save_predictions(path: str | os.PathLike, pred: Mapping[str, np.ndarray]) -> Path:
    """Write a checked predictions dict to `path` (.npz) atomically."""
    path = Path(path)
    check_predictions(pred, str(path))
    arrays = {**{k: np.asarray(pred[k]) for k in PRED_KEYS}, "dt": np.asarray(NUSC_DT)}
    atomic_write(path, lambda f: np.savez(f, **arrays), binary=True)
    return path


def load_predictions(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """A predictions.npz, checked (`check_predictions`). A path with probability 0 (e.g. MTPP's path for a padded
    lane) is not a prediction and is left out of scoring."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: predictions file not found")
    try:
        with np.load(path, allow_pickle=False) as z:
            pred = {k: z[k] for k in (*PRED_KEYS, "dt") if k in z.files}
            files = z.files
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as e:  # truncated or not an npz
        raise DataError(f"{path}: not a readable predictions file ({type(e).__name__}: {e})") from None
    if any(k not in pred for k in PRED_KEYS):
        raise DataError(
            f"{path}: predictions file lacks arrays {[k for k in PRED_KEYS if k not in pred]} (has {files})"
        )
    check_predictions(pred, str(path))
    return pred


def match_rows(pred: Mapping[str, np.ndarray], cache, rows, name: str) -> dict[int, int]:
    """{cache row: index into `pred`} for the rows of `rows` that `pred` covers; DataError for a sample that
    appears twice."""
    rows = np.asarray(rows)
    row_of = {key: int(r) for key, r in zip(sample_keys(cache, rows), rows)}
    out: dict[int, int] = {}
    for j, key in enumerate(
        zip(
            np.asarray(pred["scene"]).tolist(),
            np.asarray(pred["instance"]).tolist(),
            np.asarray(pred["keyframe"]).tolist(),
        )
    ):
        row = row_of.get((str(key[0]), str(key[1]), int(key[2])))
        if row is None:
            continue
        if row in out:
            raise DataError(f"{name}: sample {key} appears more than once")
        out[row] = j
    return out


def by_row(pred: Mapping[str, np.ndarray], cache, rows, name: str = "predictions") -> dict[int, Pred]:
    """{cache row: (paths (K, T, 2), probs (K,))} of the rows of `rows` that `pred` covers."""
    paths, probs = np.asarray(pred["paths"], np.float64), np.asarray(pred["probs"], np.float64)
    return {r: (paths[j], probs[j]) for r, j in match_rows(pred, cache, rows, name).items()}


def baseline_predictions(name: str, cache, rows, batch_size: int = 512) -> dict[str, np.ndarray]:
    """Physics baseline `name` (cv | ca | ctrv | kalman | lane_cv, one path of probability 1) on cache rows `rows`."""
    from mtpp.baselines.evaluate import baseline_paths
    from mtpp.data.batch import Batch
    from mtpp.data.dataset import SampleDataset

    rows = np.asarray(rows)
    ds = SampleDataset(cache, rows)
    paths = [
        baseline_paths(name, Batch.collate([ds[i] for i in range(s, min(s + batch_size, len(ds)))])).double().numpy()
        for s in range(0, len(ds), batch_size)
    ]  # (B, 1, T, 2) frame each
    frame = np.concatenate(paths) if paths else np.zeros((0, 1, cache.arrays["future"].shape[1], 2))
    return predictions_of(cache, rows, frame, frame=True)
