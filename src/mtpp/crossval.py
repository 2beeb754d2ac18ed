"""Leave-one-scene-out cross-validation on real scenes: `python -m mtpp.crossval --dataroot DIR`.

For every scene S of the ScenarioNet folder DIR and every method, `train.py` trains on the other scenes and
tests on S (`data.split.kind=scenes data.split.test=[S] data.split.val=train`: with 4 training scenes there
is no held-out validation scene, so the checkpoint is chosen on the training scenes, never on S). The physics
baselines are scored by the same run on exactly MTPP's test samples. Pooled over the folds, each fold weighted
by its number of test samples (a pooled mean over all test samples), the table gives ADE/FDE at 1-6 s.

Methods (each a label and a list of train.py overrides, in conf/crossval.yaml): `recipe` is `experiment=real`
(pre-training on the synthetic world, cached, then fine-tuning with the model options); `paper` is the paper's model
and loss (no prior, MSE in m^2, no label smoothing, lr 5e-4), trained on the real scenes only with the same budget.
A fold whose metrics.json exists is not rerun (delete the folder, or pass --rerun).
"""

from __future__ import annotations

import argparse
import json
import shlex
import subprocess
import sys
from pathlib import Path

from mtpp.cli import CONF_DIR
from mtpp.metrics import HORIZONS_S

BASELINES = ("cv", "ca", "ctrv", "kalman")


def load_methods(path: Path | None = None) -> tuple[dict[str, list[str]], dict[str, str], dict[str, tuple[str, ...]]]:
    """(methods: {name: train.py overrides}, labels: {name: table label}, groups: {name: method names}) of
    conf/crossval.yaml (`path`); a method without a label or a list of overrides, or a group naming an unknown
    method, is a one-line error."""
    from omegaconf import OmegaConf

    path = Path(CONF_DIR) / "crossval.yaml" if path is None else path
    conf = OmegaConf.to_container(OmegaConf.load(path), resolve=True)
    methods, labels = {}, {}
    for name, m in conf["methods"].items():
        if not isinstance(m, dict) or not isinstance(m.get("label"), str) or not isinstance(m.get("overrides"), list):
            raise SystemExit(f"mtpp: error: {path}: method {name!r} needs a label and a list of overrides")
        methods[name], labels[name] = [str(o) for o in m["overrides"]], m["label"]
    groups = {name: tuple(members) for name, members in conf["groups"].items()}
    for name, members in groups.items():
        if unknown := [m for m in members if m not in methods]:
            raise SystemExit(f"mtpp: error: {path}: group {name!r} names unknown methods {unknown}")
    return methods, labels, groups


METHODS, LABELS, GROUPS = load_methods()


def samples_per_scene(dataroot: str, extra: list[str]) -> dict[str, int]:
    """{scene: processed samples} of the folder, through the recipe's data config (builds the shared cache)."""
    import numpy as np
    from hydra import compose, initialize_config_dir
    from hydra.utils import instantiate

    data_extra = [o for o in extra if o.startswith(("data.", "+data.", "paths."))]
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        cfg = compose("train", overrides=[*METHODS["recipe"], f"data.dataroot={dataroot}", *data_extra])
    dm = instantiate(cfg.data)
    dm.prepare_data()
    dm.setup("fit")
    names = list(dm.cache.meta["scenes"])
    counts = np.bincount(np.asarray(dm.cache.arrays["scene"]), minlength=len(names))
    return {n: int(c) for n, c in sorted(zip(names, counts))}


def fold_command(method: str, dataroot: str, scene: str, run_dir: Path, extra: list[str]) -> list[str]:
    if "pretrain=null" in METHODS[method]:  # overrides of the pre-training do not apply to a method without one
        extra = [o for o in extra if not o.lstrip("+~").startswith("pretrain.")]
    return [
        "python",
        "train.py",
        *METHODS[method],
        f"data.dataroot={dataroot}",
        "data.split.kind=scenes",
        f"data.split.test=[{scene}]",
        "data.split.val=train",
        "test=true",
        "data.max_eval_samples=null",
        "trainer.check_val_every_n_epoch=5",  # validation is on the training scenes: a checkpoint choice only
        f"baseline_rows=[{','.join(BASELINES)}]",
        *extra,
        f"hydra.run.dir={run_dir}",
    ]


def run_folds(args: argparse.Namespace) -> dict[str, dict[str, dict]]:
    """{method: {scene: metrics.json}}, training the folds that have none yet."""
    out: dict[str, dict[str, dict]] = {}
    counts = samples_per_scene(args.dataroot, list(args.extra))
    scenes = [s for s, n in counts.items() if n > 0]
    if len(scenes) < 2:
        raise SystemExit(
            f"mtpp: error: {args.dataroot}: leave-one-scene-out needs >= 2 scenes with samples, found {counts}"
        )
    args.without_samples = [s for s, n in counts.items() if n == 0]
    for s in args.without_samples:
        print(f"{s}: no samples after processing: no fold (its scene still trains the other folds)", flush=True)
    for method in args.methods:
        out[method] = {}
        for scene in scenes:
            run = args.out / method / scene
            metrics = run / "metrics.json"
            if args.rerun or not metrics.is_file():
                argv = fold_command(method, args.dataroot, scene, run, list(args.extra))
                print("+", " ".join(shlex.quote(a) for a in argv), flush=True)
                if subprocess.run([sys.executable if a == "python" else a for a in argv]).returncode != 0:
                    raise SystemExit(f"mtpp: error: fold {method}/{scene} failed (its log: {run})")
            out[method][scene] = json.loads(metrics.read_text())
    return out


def pooled(folds: dict[str, dict]) -> dict[str, dict[str, float]]:
    """{row label: {ADE_1s..FDE_6s, samples}}: each fold's means weighted by its test samples."""
    rows: dict[str, dict[str, float]] = {}
    first = next(iter(folds.values()))
    prefixes = {"MTPP": "test/"} | {
        b.upper(): f"baseline/{b}/test/" for b in BASELINES if f"baseline/{b}/test/ADE_1s" in first
    }
    for label, prefix in prefixes.items():
        total, sums = 0, {}
        for m in folds.values():
            n = int(m["data/samples_test"])
            total += n
            for kind in ("ADE", "FDE"):
                for t in HORIZONS_S:
                    key = f"{kind}_{t}s"
                    sums[key] = sums.get(key, 0.0) + n * float(m[prefix + key])
            for key in ("lane_acc", "lane_acc_middle"):
                if label == "MTPP" and f"test/{key}" in m:
                    sums[key] = sums.get(key, 0.0) + n * float(m[f"test/{key}"])
        rows[label] = {k: v / total for k, v in sums.items()} | {"samples": total}
    return rows


def table(results: dict[str, dict[str, dict[str, float]]]) -> str:
    """Markdown: one row per method and baseline (baselines once: they are the same on every method's folds)."""
    rows: list[tuple[str, dict]] = []
    baselines: dict[str, dict] = {}
    for method, pooled_rows in results.items():
        rows.append((LABELS.get(method, method), pooled_rows["MTPP"]))
        for name, r in pooled_rows.items():
            if name != "MTPP":
                baselines.setdefault(name, r)
    rows += list(baselines.items())
    cols = [f"ADE@{t}s" for t in HORIZONS_S] + [f"FDE@{t}s" for t in HORIZONS_S]
    best = {c: min(r[c.replace("@", "_")] for _n, r in rows) for c in cols}
    lines = [
        "| method | " + " | ".join(cols) + " | lane acc (always middle) | samples |",
        "|---|" + "---:|" * (len(cols) + 2),
    ]
    for name, r in rows:
        cells = []
        for c in cols:
            v = r[c.replace("@", "_")]
            cells.append(f"**{v:.2f}**" if abs(v - best[c]) < 5e-3 else f"{v:.2f}")
        acc = f"{r['lane_acc']:.3f} ({r['lane_acc_middle']:.3f})" if "lane_acc_middle" in r else "–"
        lines.append(f"| {name} | " + " | ".join(cells) + f" | {acc} | {r['samples']} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(prog="mtpp-crossval", description=__doc__.split("\n")[0])
    p.add_argument("--dataroot", default="../shared/data/nuscenes-mini-scenarionet", help="ScenarioNet scenes")
    p.add_argument("--out", type=Path, default=Path("outputs/crossval"), help="one folder per method and fold")
    p.add_argument(
        "--methods",
        nargs="+",
        default=list(GROUPS["default"]),
        choices=list(METHODS),
        help="the recipe, the paper's defaults, and ablations of the recipe",
    )
    p.add_argument("--extra", nargs="*", default=[], help="train.py overrides appended to every fold")
    p.add_argument("--rerun", action="store_true", help="train every fold again")
    args = p.parse_args(argv)
    folds = run_folds(args)
    results = {m: pooled(f) for m, f in folds.items()}
    from mtpp.cli import provenance

    metas = [m for f in folds.values() for m in f.values()]
    commits = sorted({m.get("code/commit", "unknown") for m in metas})
    md = table(results)
    summary = {
        "methods": results,
        "folds": {m: sorted(f) for m, f in folds.items()},
        "table": md,
        "scenes_without_samples": args.without_samples,
        "dataroot": args.dataroot,
        "extra": list(args.extra),
        "code/commit": ", ".join(commits),
        "code/dirty": any(m.get("code/dirty") for m in metas),
        "crossval/code": provenance()["code/commit"],
        "seconds": {m: {s: r.get("run/seconds") for s, r in f.items()} for m, f in folds.items()},
        "pretrain_seconds": max((r.get("pretrain/seconds") or 0 for r in metas), default=0) or None,
        **{k: metas[0][k] for k in ("choice/smoothing", "choice/target", "choice/leaks_future") if k in metas[0]},
    }
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "crossval.json").write_text(json.dumps(summary, indent=1))
    (args.out / "crossval.md").write_text(md + "\n")
    print(md)
    print(f"written to {args.out / 'crossval.json'}")


if __name__ == "__main__":
    main()
