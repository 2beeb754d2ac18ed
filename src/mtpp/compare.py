"""`python -m mtpp.compare predictions={MTPP: a.npz} baselines=[cv,kalman]`: score physics baselines and
prediction files (eval.py's predictions.npz format) on the same test samples of one processed split.

Rows are matched by (scene, instance, keyframe); only the samples every method covers are scored. The
ground truth is the cache's future in world coordinates (world = R(rotation) @ p + origin).

A path whose probability is not > 0 does not exist: MTPP writes one path per candidate lane, and a padded
lane's path has probability exactly 0. Such paths are never the most probable path and never enter
minADE/minFDE, which take the top min(TOP_K, K) paths among those with probability > 0 (fewer for a
sample with fewer real paths); a sample without any real path is a DataError. A single-path method
(K = 1) has no min keys.
"""

from __future__ import annotations

import logging
from pathlib import Path

import hydra
import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf

from mtpp.cli import CONF_DIR, provenance, run_guarded
from mtpp.errors import ConfigError, DataError
from mtpp.fsutil import write_json_atomic
from mtpp.metrics import HORIZONS_S as HORIZONS
from mtpp.metrics import STEPS_PER_SECOND, displacement_metrics
from mtpp.metrics.offroad import OffRoadRate, offroad_flags
from mtpp.predictions import baseline_predictions, check_predictions, ground_truth_world, load_predictions, match_rows

log = logging.getLogger("mtpp.compare")

TOP_K = 3  # minADE/minFDE over the 3 most probable paths (fewer if a method has fewer)


@torch.no_grad()
def score_method(
    cache, rows: np.ndarray, paths: np.ndarray, probs: np.ndarray, prefix: str = "test/", top_k: int = TOP_K
) -> dict[str, float]:
    """Metrics of (N, K, T, 2) world paths on cache rows `rows` (N,): ADE/FDE at 1-6 s of the most
    probable path, minADE/minFDE over the top min(top_k, K) paths where K > 1, and the off-road rate of its first
    t seconds, at each horizon t the paths reach (`horizon_s`: the longest; 2 Hz steps).

    Only paths with probability > 0 exist: the top-k and the min are taken among them (a sample with
    fewer than k real paths uses the ones it has), keyed minADE_{k} with k = min(top_k, K) all the same.
    Raises DataError if a sample has no path with probability > 0."""
    target = torch.as_tensor(ground_truth_world(cache, rows))  # (N, T, 2)
    paths_t, probs_t = torch.as_tensor(paths, dtype=torch.float64), torch.as_tensor(probs, dtype=torch.float64)
    horizons = tuple(t for t in HORIZONS if t * STEPS_PER_SECOND <= min(paths.shape[2], target.shape[1]))
    if not horizons:
        raise DataError(f"paths of {paths.shape[2]} steps are shorter than the 1 s horizon")
    real = probs_t > 0  # (N, K): a path of probability 0 (a padded lane's) does not exist
    empty = np.flatnonzero(~real.any(dim=1).numpy())
    if len(empty):
        raise DataError(
            f"{len(empty)} sample(s) have no path with probability > 0 (cache rows "
            f"{np.asarray(rows)[empty[:5]].tolist()}{' ...' if len(empty) > 5 else ''})"
        )
    K = paths.shape[1]
    k = min(top_k, K)
    rank = probs_t.masked_fill(~real, float("-inf"))  # real paths first, most probable first
    order = torch.argsort(rank, dim=1, descending=True, stable=True)[:, :k]  # (N, k)
    top = torch.take_along_dim(paths_t, order[:, :, None, None], dim=1)  # (N, k, T, 2)
    metrics = displacement_metrics(prefix, num_paths=k, horizons_s=horizons)
    metrics.update(
        top, torch.take_along_dim(probs_t, order, dim=1), target, valid=torch.take_along_dim(real, order, dim=1)
    )
    out = {name: float(v) for name, v in metrics.compute().items() if K > 1 or "min" not in name}
    out[f"{prefix}horizon_s"] = float(horizons[-1])
    best = top[:, 0].numpy()  # (N, T, 2), the most probable path
    scenes = np.asarray(cache.arrays["scene"])[rows]
    for t in horizons:  # over the first t seconds: a 3 s file has no 6 s rate
        offroad, known = offroad_flags(best[:, : t * STEPS_PER_SECOND], scenes, cache)
        rate = OffRoadRate()
        rate.update(torch.from_numpy(offroad), torch.from_numpy(known))
        if known.any():  # no drivable geometry at all: no rate (never NaN in compare.json)
            out[f"{prefix}offroad_rate_{t}s"] = float(rate.compute())
        out[f"{prefix}offroad_excluded"] = float(rate.excluded)
    return out


def score_predictions(
    dm, split: str, named_predictions: dict[str, dict[str, np.ndarray]], top_k: int = TOP_K
) -> dict[str, dict[str, float]]:
    """Score every method on the samples of `split` that all of them cover.

    Args:
        dm: a set-up MTPPDataModule (`.cache`, `.rows[split]`).
        named_predictions: {method: {scene, instance, keyframe (N,), paths (N, K, T, 2) world, probs (N, K)}}.

    Returns:
        {method: {f"{split}/ADE_1s": m, ..., f"{split}/minADE_3_6s" (K > 1; over the paths with probs > 0),
        f"{split}/offroad_rate_6s": r (per horizon the paths reach), f"{split}/horizon_s": the longest,
        f"{split}/offroad_excluded": samples without drivable geometry, f"{split}/samples": n (scored, common
        to all), f"{split}/predictions": rows in the method's file, f"{split}/matched": samples of the split
        it covers, f"{split}/coverage": matched / split size}}.
    """
    if not named_predictions:
        raise ConfigError("nothing to compare: give baselines=[cv,...] and/or predictions={name: file.npz}")
    rows = np.asarray(dm.rows[split])
    matches = {}
    for name, pred in named_predictions.items():
        check_predictions(pred, name)
        matches[name] = match_rows(pred, dm.cache, rows, name)
        log.info(
            "%s: %d predictions, %d of the %d %s samples",
            name,
            len(pred["paths"]),
            len(matches[name]),
            len(rows),
            split,
        )
    common = set(rows.tolist())
    for m in matches.values():
        common &= m.keys()
    if not common:
        raise DataError(
            f"no {split} sample is covered by every method ({ {n: len(m) for n, m in matches.items()} } matched)"
        )
    scored = np.array(sorted(common), np.int64)
    prefix = f"{split}/"
    results = {}
    for name, pred in named_predictions.items():
        idx = np.array([matches[name][r] for r in scored])
        res = score_method(
            dm.cache, scored, np.asarray(pred["paths"])[idx], np.asarray(pred["probs"])[idx], prefix, top_k
        )
        res.update(
            {
                f"{prefix}samples": float(len(scored)),
                f"{prefix}predictions": float(len(pred["paths"])),
                f"{prefix}matched": float(len(matches[name])),
                f"{prefix}coverage": len(matches[name]) / len(rows),
            }
        )
        results[name] = res
    return results


def comparison_table(results: dict[str, dict[str, float]], prefix: str = "test/", top_k: int = TOP_K) -> str:
    """Markdown: methods as rows; ADE/FDE at 1-6 s, minADE/minFDE and the off-road rate at 6 s ("–" for a method
    whose paths end earlier), coverage."""
    cols = (
        [(f"ADE_{t}s", f"ADE {t}s") for t in HORIZONS]
        + [(f"FDE_{t}s", f"FDE {t}s") for t in HORIZONS]
        + [(f"minADE_{top_k}_6s", f"minADE_{top_k} 6s"), (f"minFDE_{top_k}_6s", f"minFDE_{top_k} 6s")]
    )
    lines = [
        "| method | " + " | ".join(c[1] for c in cols) + " | off-road % 6s | samples | coverage % |",
        "|---|" + "---:|" * (len(cols) + 3),
    ]
    for name, m in results.items():
        vals = [f"{m[prefix + c]:.2f}" if prefix + c in m else "–" for c, _ in cols]
        rate = m.get(prefix + "offroad_rate_6s")
        vals.append("–" if rate is None else f"{100 * rate:.1f}")
        vals.append(f"{int(m.get(prefix + 'samples', 0))}")
        vals.append(f"{100 * m.get(prefix + 'coverage', float('nan')):.1f}")
        lines.append(f"| {name} | " + " | ".join(vals) + " |")
    return "\n".join(lines)


def coverage_table(results: dict[str, dict[str, float]], prefix: str = "test/") -> str:
    """Markdown: per method, its predictions, the split samples they cover, and the common samples scored."""
    lines = [
        "| method | predictions | split samples covered | coverage % | scored (common) |",
        "|---|---:|---:|---:|---:|",
    ]
    for name, m in results.items():
        lines.append(
            f"| {name} | {int(m[prefix + 'predictions'])} | {int(m[prefix + 'matched'])} | "
            f"{100 * m[prefix + 'coverage']:.1f} | {int(m[prefix + 'samples'])} |"
        )
    return "\n".join(lines)


def compare(cfg: DictConfig) -> dict[str, dict[str, float]]:
    """Build the DataModule, gather the methods, score them on the common samples, write compare.{md,json}."""
    from hydra.utils import instantiate

    out_dir = Path(cfg.paths.output_dir)
    baselines = [str(b) for b in (cfg.get("baselines") or [])]
    files = cfg.get("predictions") or {}
    files = OmegaConf.to_container(files, resolve=True) if OmegaConf.is_config(files) else files
    if not isinstance(files, dict):
        raise ConfigError(f"predictions must be a mapping {{name: path.npz}}, got {files!r}")
    from mtpp.baselines.evaluate import NAMES

    unknown = [b for b in baselines if b not in NAMES]
    if unknown:
        raise ConfigError(f"unknown baselines {unknown}; choose from {list(NAMES)}")
    if not baselines and not files:
        raise ConfigError("nothing to compare: give baselines=[cv,...] and/or predictions={name: file.npz}")
    clash = [str(n) for n in files if str(n) in {b.upper() for b in baselines}]
    if clash:
        raise ConfigError(f"method name {clash[0]!r} is used by a baseline and a predictions file")
    loaded = {str(name): load_predictions(path) for name, path in files.items()}  # fail before processing
    dm = instantiate(cfg.data)
    dm.prepare_data()
    dm.setup("test")
    if cfg.split not in dm.rows:
        raise ConfigError(f"split must be one of {sorted(dm.rows)}, got {cfg.split!r}")
    named = {b.upper(): baseline_predictions(b, dm.cache, dm.rows[cfg.split], dm.eval_batch_size) for b in baselines}
    named.update(loaded)
    results = score_predictions(dm, cfg.split, named)
    prefix = f"{cfg.split}/"
    table = comparison_table(results, prefix) + "\n\n" + coverage_table(results, prefix)
    out_dir.mkdir(parents=True, exist_ok=True)
    tmp = out_dir / ".compare.md.tmp"
    tmp.write_text(table + "\n")
    tmp.replace(out_dir / "compare.md")
    write_json_atomic(
        out_dir / "compare.json",
        {
            "split": cfg.split,
            "samples_in_split": int(len(dm.rows[cfg.split])),
            "methods": results,
            **dm.evaluation_choices,
            **provenance(),
            "sources": {
                **{b.upper(): f"baseline:{b}" for b in baselines},
                **{str(k): str(v) for k, v in files.items()},
            },
            "table": table,
        },
        allow_nan=False,
    )
    print(table)
    return results


@hydra.main(version_base="1.3", config_path=CONF_DIR, config_name="compare")
def main(cfg: DictConfig) -> None:
    run_guarded(compare, cfg)


if __name__ == "__main__":
    main()
