"""Seed ensembles of cross-validation folds: `python -m mtpp.ensemble --runs OUT_SEED0 OUT_SEED1 ... --method recipe`.

Each `--runs` folder is an `mtpp.crossval --out` of the same method, folds and data with another training seed.
For every fold (test scene), the tested checkpoints of the seeds score the fold's test samples in one pass: the
ensemble's paths are the seeds' paths averaged lane by lane (the K paths are the same candidate lanes in every
model) and its lane probabilities the seeds' averaged. The pooled table (every fold's test samples at once, the
metrics of mtpp.metrics against the raw annotations) gives the ensemble, each seed alone and CV on exactly the
same samples, and the ensemble's cost: the seeds' training (pre-training and folds) summed.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from mtpp.cli import fail
from mtpp.errors import ConfigError, MTPPError
from mtpp.metrics import displacement_metrics
from mtpp.report.text import metric_table


def fold_runs(runs: list[Path], method: str, least: int = 2) -> dict[str, list[Path]]:
    """{test scene: its fold folder in each of `runs`}; the seeds must hold the same finished folds, trained on the
    same data (their composed `data` configs equal), and be `least` at least, else a one-line ConfigError naming the
    folder."""
    from omegaconf import OmegaConf

    folds: dict[str, list[Path]] = {}
    seen = [r.resolve() for r in runs]
    if len(set(seen)) < len(seen):
        twice = next(r for r in runs if seen.count(r.resolve()) > 1)
        raise ConfigError(f"--runs names {twice} twice: an ensemble of one model with itself")
    for run in runs:
        summary = run / "crossval.json"
        if not summary.is_file():
            raise ConfigError(f"{summary}: not found (is {run} an mtpp.crossval --out that finished?)")
        scenes = json.loads(summary.read_text())["folds"].get(method)
        if scenes is None:
            raise ConfigError(f"{summary}: holds no folds of method {method!r}")
        for scene in scenes:
            folds.setdefault(scene, []).append(run / method / scene)
    if len(runs) < least:
        raise ConfigError("an ensemble needs the folds of at least 2 seeds (--runs; one with --predictions)")
    uneven = {s: len(f) for s, f in folds.items() if len(f) != len(runs)}
    if uneven:
        raise ConfigError(f"the --runs do not hold the same folds: {uneven} of {len(runs)} runs")
    for scene, dirs in folds.items():
        data = [OmegaConf.to_container(OmegaConf.load(d / ".hydra" / "config.yaml"))["data"] for d in dirs]
        for d, other in zip(dirs[1:], data[1:]):
            if other != data[0]:
                raise ConfigError(f"{d}: fold {scene} was trained on other data than {dirs[0]}")
    return dict(sorted(folds.items()))


def tested_checkpoint(fold: Path) -> Path:
    """The checkpoint a fold's test scored (metrics.json `ckpt/tested`), inside the fold folder where it is there
    (a moved or copied run), else where it was written."""
    tested = Path(json.loads((fold / "metrics.json").read_text())["ckpt/tested"])
    inside = fold / "checkpoints" / tested.name
    return inside if inside.is_file() else tested


def _datamodule(fold: Path):
    from hydra.utils import instantiate
    from omegaconf import OmegaConf

    dm = instantiate(OmegaConf.load(fold / ".hydra" / "config.yaml").data)
    dm.prepare_data()
    dm.setup("test")
    return dm


@torch.no_grad()
def score_folds(
    folds: dict[str, list[Path]], predictions: list | None = None
) -> tuple[dict[str, dict[str, float]], int]:
    """({row: pooled metrics}, samples): the ensemble, each seed alone (`seed <i>`) and CV, over every fold's test
    samples. `predictions`, a list: each fold's predictions dict of the ensemble (mtpp.predictions) is appended."""
    from mtpp.baselines.evaluate import baseline_paths
    from mtpp.checkpoints import load_module
    from mtpp.predictions import predictions_of

    n_seeds = len(next(iter(folds.values())))
    rows = {"ensemble": displacement_metrics("", 3), "CV": displacement_metrics("", 1)}
    rows |= {f"seed {i}": displacement_metrics("", 3) for i in range(n_seeds)}
    samples = 0
    for scene, dirs in folds.items():
        dm = _datamodule(dirs[0])
        models = []
        for d in dirs:
            models.append(load_module(tested_checkpoint(d)).eval())
        kept: dict[str, list] = {"rows": [], "paths": [], "probs": []}
        for batch in dm.eval_dataloader("test"):
            valid = batch.lane_mask | ~batch.lane_mask.any(dim=-1, keepdim=True)  # (B, K): the lanes that exist
            outs = [m(batch) for m in models]
            for i, o in enumerate(outs):
                rows[f"seed {i}"].update(o.paths, o.probs, batch.future, valid=valid)
            paths = torch.stack([o.paths for o in outs]).mean(0)  # (B, K, T, 2): lane by lane
            probs = torch.stack([o.probs for o in outs]).mean(0)  # (B, K)
            rows["ensemble"].update(paths, probs, batch.future, valid=valid)
            kept["rows"].append(batch.index.numpy())
            kept["paths"].append(paths.numpy())
            kept["probs"].append((probs * valid).numpy())  # a padded lane's path: probability 0, not scored
            cv = baseline_paths("cv", batch)  # (B, 1, T, 2): the physics baseline, as crossval's CV row
            rows["CV"].update(cv, torch.ones(len(batch), 1), batch.future)
            samples += len(batch)
        if predictions is not None:
            cat = {k: np.concatenate(v) for k, v in kept.items()}
            predictions.append(predictions_of(dm.cache, cat["rows"], cat["paths"], cat["probs"], frame=True))
        print(f"fold {scene}: {len(dm.rows['test'])} test samples, {len(models)} seeds", flush=True)
    return {name: {k: float(v) for k, v in m.compute().items()} for name, m in rows.items()}, samples


def cost_seconds(folds: dict[str, list[Path]]) -> dict[str, float]:
    """Training seconds of the seeds: their folds', and their pre-trainings' (each counted once per seed)."""
    folds_s, pre = 0.0, {}
    for dirs in folds.values():
        for d in dirs:
            m = json.loads((d / "metrics.json").read_text())
            folds_s += fold_seconds(m)
            if m.get("pretrain/ckpt"):
                key = Path(m["pretrain/ckpt"]).parent.parent.name  # <data_dir>/pretrain/<key>/checkpoints/*.ckpt
                pre[key] = float(m.get("pretrain/seconds") or 0)
    return {"folds": round(folds_s, 1), "pretrainings": round(sum(pre.values()), 1), "pretrained_models": len(pre)}


def fold_seconds(metrics: dict) -> float:
    """A fold's own training seconds: run/fit_seconds; for runs from before it, run/seconds less a pre-training it
    includes (one it made, or waited for in a parallel launch: then the run took longer than the pre-training)."""
    if "run/fit_seconds" in metrics:
        return float(metrics["run/fit_seconds"])
    run, pre = float(metrics.get("run/seconds") or 0), float(metrics.get("pretrain/seconds") or 0)
    return run - pre if pre and run > pre else run


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(prog="mtpp-ensemble", description=__doc__.split("\n")[0])
    p.add_argument("--runs", nargs="+", type=Path, required=True, help="mtpp.crossval --out folders, one per seed")
    p.add_argument("--method", default="recipe", help="the crossval method whose folds are ensembled")
    p.add_argument("--out", type=Path, help="write ensemble.json and ensemble.md here")
    p.add_argument(
        "--predictions",
        type=Path,
        help="also write the ensemble's paths of every fold's test samples as one predictions .npz (for "
        "mtpp.compare; one --runs folder: that seed's folds alone)",
    )
    args = p.parse_args(argv)
    parts: list | None = [] if args.predictions else None
    try:
        folds = fold_runs(list(args.runs), args.method, least=1 if args.predictions else 2)
        rows, samples = score_folds(folds, parts)
        if parts is not None:
            from mtpp.predictions import concat, save_predictions

            save_predictions(args.predictions, concat(parts))
    except MTPPError as e:
        fail(str(e))
    table = metric_table(rows, prefix="")
    cost = cost_seconds(folds)
    print(table)
    print(
        f"{samples} test samples over {len(folds)} folds; ensemble of {len(args.runs)} seeds: training "
        f"{cost['pretrainings'] / 60:.1f} min of {cost['pretrained_models']} pre-trainings + "
        f"{cost['folds'] / 60:.1f} min of folds, and {len(args.runs)}x one model's inference"
    )
    if args.out:
        args.out.mkdir(parents=True, exist_ok=True)
        body = {"rows": rows, "samples": samples, "folds": {s: [str(d) for d in f] for s, f in folds.items()}}
        body |= {"cost_seconds": cost, "method": args.method, "runs": [str(r) for r in args.runs]}
        (args.out / "ensemble.json").write_text(json.dumps(body, indent=1))
        (args.out / "ensemble.md").write_text(table + "\n")


if __name__ == "__main__":
    main()
