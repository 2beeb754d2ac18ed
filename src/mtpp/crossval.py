"""Leave-one-scene-out cross-validation on real scenes: `python -m mtpp.crossval --dataroot DIR`.

For every scene S of the ScenarioNet folder DIR and every method, `train.py` trains on the other scenes and
tests on S (`data.split.kind=scenes data.split.test=[S] data.split.val=train`: with 4 training scenes there
is no held-out validation scene, so the checkpoint is chosen on the training scenes, never on S; `--val fewest`
holds out one). The physics
baselines are scored by the same run on exactly MTPP's test samples. Pooled over the folds, each fold weighted
by its number of test samples (a pooled mean over all test samples), the table gives ADE/FDE at 1-6 s.

Methods (each a label and a list of train.py overrides, in conf/crossval.yaml): `recipe` is `experiment=real`
(pre-training on the synthetic world, cached, then fine-tuning with the model options); `paper` is the paper's model
and loss (no prior, MSE in m^2, no label smoothing, lr 5e-4), trained on the real scenes only with the same budget.
The folds of a method are one Hydra multirun of train.py (a job per test scene, `hydra.sweep.subdir` its
scene) on `--launcher` (basic: one after the other; joblib: parallel processes; submitit_*: a cluster); the fold
definition is mtpp.data.split.leave_one_scene_out, Trajectron++'s too (`--val fewest` is its held-out validation).
A fold whose metrics.json exists is not rerun (delete the folder, or pass --rerun) if its composed config (its
`.hydra/config.yaml`) is this command's; a fold trained with another config is refused, naming the keys that
differ. A fold without metrics.json (a killed one) is trained afresh. The folds' train.py processes die with this
one (even on SIGKILL, on Linux), and `--out` is this process's while it runs (mtpp.rundir.lock): no fold is trained
twice at once.
"""

from __future__ import annotations

import argparse
import ctypes
import json
import os
import shlex
import shutil
import signal
import subprocess
import sys
from pathlib import Path

from mtpp.baselines.evaluate import NAMES
from mtpp.cli import CONF_DIR, fail
from mtpp.data.split import VALIDATIONS, leave_one_scene_out
from mtpp.errors import ConfigError
from mtpp.metrics import HORIZONS_S, lane_choice_scores
from mtpp.rundir import holder, lock

BASELINES = NAMES  # every physics baseline, scored by each fold's run on its test samples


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


def compose_train(overrides: list[str]):
    """conf/train.yaml composed with train.py `overrides` (hydra.* ones left out), as train.py composes it."""
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        return compose("train", overrides=[o for o in overrides if not o.startswith("hydra.")])


def recipe_data(dataroot: str, overrides: list[str], stage: str = "fit"):
    """The recipe's data module of the folder (its data config plus `overrides`), prepared and set up for `stage`
    (builds the shared cache)."""
    from hydra.utils import instantiate

    dm = instantiate(compose_train([*METHODS["recipe"], f"data.dataroot={dataroot}", *overrides]).data)
    dm.prepare_data()
    dm.setup(stage)
    return dm


def samples_per_scene(dataroot: str, extra: list[str]) -> dict[str, int]:
    """{scene: processed samples} of the folder, through the recipe's data config (builds the shared cache)."""
    data_extra = [o for o in extra if o.startswith(("data.", "+data.", "paths."))]
    return dict(sorted(recipe_data(dataroot, data_extra).scene_counts().items()))


LAUNCHERS = ("basic", "joblib", "submitit_local", "submitit_slurm")  # hydra/launcher options the folds run on


def _fold_overrides(method: str, dataroot: str, test: str, val: str, extra: list[str]) -> list[str]:
    """train.py overrides of the folds of `method` whose data.split.test is `test`, but the run folder."""
    if "pretrain=null" in METHODS[method]:  # overrides of the pre-training do not apply to a method without one
        extra = [o for o in extra if not o.lstrip("+~").startswith("pretrain.")]
    return [
        *METHODS[method],
        f"data.dataroot={dataroot}",
        "data.split.kind=scenes",
        f"data.split.test={test}",
        f"data.split.val={val}",  # train | fewest: mtpp.data.split.fold_validation, as Trajectron++'s folds
        "test=true",
        "data.max_eval_samples=null",
        "trainer.check_val_every_n_epoch=5",  # with val=train, validation on the training scenes: a checkpoint choice
        f"baseline_rows=[{','.join(BASELINES)}]",
        *extra,
    ]


def _scene(name: str) -> str:
    """A scene name as a Hydra list element (quoted unless plain)."""
    plain = name.replace("-", "").replace("_", "").replace(".", "").isalnum()
    return name if plain else "'" + name.replace("\\", "\\\\").replace("'", "\\'") + "'"


def fold_command(
    method: str, dataroot: str, scene: str, run_dir: Path, extra: list[str], val: str = "train"
) -> list[str]:
    """The train.py command of one fold: what its multirun job composes (a finished fold's config is compared to it)."""
    return [
        "python",
        "train.py",
        *_fold_overrides(method, dataroot, f"[{_scene(scene)}]", val, extra),
        f"hydra.run.dir={run_dir}",
    ]


def sweep_command(
    method: str,
    dataroot: str,
    scenes: list[str],
    out: Path,
    extra: list[str],
    val: str = "train",
    launcher: str = "basic",
) -> list[str]:
    """One Hydra multirun of train.py over the folds `scenes` of `method`: a job per test scene, in
    `<out>/<method>/<scene>/` (hydra.sweep.subdir is the job's own data.split.test), on `hydra/launcher=<launcher>`
    (joblib runs folds in parallel processes, submitit_slurm on a cluster; hydra.launcher.* settings go in --extra)."""
    return [
        "python",
        "train.py",
        "--multirun",
        *_fold_overrides(method, dataroot, ",".join(f"[{_scene(s)}]" for s in scenes), val, extra),
        f"hydra.sweep.dir={out / method}",
        "hydra.sweep.subdir=${data.split.test.0}",
        *([] if launcher == "basic" else [f"hydra/launcher={launcher}"]),
    ]


def _flat(d, prefix: str = "") -> dict:
    if not isinstance(d, dict):
        return {prefix[:-1]: d}
    return {k: v for key, value in d.items() for k, v in _flat(value, f"{prefix}{key}.").items()}


def config_changes(run: Path, argv: list[str]) -> list[str]:
    """The keys (`key: trained, now`, at most 3) where the composed config of fold command `argv` differs from the
    config the fold in `run` was trained with (its .hydra/config.yaml); [] when they are the same."""
    from omegaconf import OmegaConf

    try:
        trained = _flat(OmegaConf.to_container(OmegaConf.load(run / ".hydra" / "config.yaml")))
    except (OSError, ValueError) as e:
        return [f"its .hydra/config.yaml cannot be read ({e})"]
    now = _flat(OmegaConf.to_container(compose_train(argv[2:])))
    keys = sorted(k for k in trained.keys() | now.keys() if trained.get(k) != now.get(k))
    return [f"{k}: {trained.get(k)}, now {now.get(k)}" for k in keys[:3]] + (["..."] if len(keys) > 3 else [])


def _die_with_parent(parent: int, prctl) -> None:
    """In a fold's train.py, before it starts (Linux): SIGKILL when this process dies, so no fold trains unowned."""
    prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    if os.getppid() != parent:  # it died before that
        os._exit(1)


def _run_owned(argv: list[str]) -> int:
    """Run `argv` (python = this interpreter) as a child that dies with this process; its exit code."""
    preexec = None
    if sys.platform.startswith("linux"):
        prctl, parent = ctypes.CDLL(None, use_errno=True).prctl, os.getpid()
        preexec = lambda: _die_with_parent(parent, prctl)  # noqa: E731
    return subprocess.run([sys.executable if a == "python" else a for a in argv], preexec_fn=preexec).returncode


def pending_folds(args: argparse.Namespace, method: str, scenes: list[str]) -> list[str]:
    """The scenes whose fold of `method` must be trained: all with --rerun, else those without metrics.json. A
    finished fold trained with another config than this command's is refused, naming the keys that differ; a
    pending fold's folder is removed (a killed fold is trained afresh), unless another process is training it."""
    todo = []
    for scene in scenes:
        run = args.out / method / scene
        if not args.rerun and (run / "metrics.json").is_file():
            argv = fold_command(method, args.dataroot, scene, run, list(args.extra), args.val)
            if changes := config_changes(run, argv):
                fail(
                    f"fold {method}/{scene} in {run} was trained with another config "
                    f"({'; '.join(changes)}); pass --rerun to train the folds again, or use another --out"
                )
            continue
        pid = holder(run)
        if pid is not None:
            fail(f"{run} is being trained by another process (pid {pid}); wait for it to end")
        shutil.rmtree(run, ignore_errors=True)
        todo.append(scene)
    return todo


def run_folds(args: argparse.Namespace) -> dict[str, dict[str, dict]]:
    """{method: {scene: metrics.json}}, training the folds that have none yet: one Hydra multirun per method."""
    out: dict[str, dict[str, dict]] = {}
    try:
        lock(args.out)
    except ConfigError as e:
        fail(f"--out {e}")
    counts = samples_per_scene(args.dataroot, list(args.extra))
    try:
        folds = leave_one_scene_out(counts, args.val)
    except ConfigError as e:
        fail(f"{args.dataroot}: {e}")
    scenes = [f["test"][0] for f in folds]
    args.fold_scenes = {f["test"][0]: f for f in folds}
    args.without_samples = [s for s, n in counts.items() if n == 0]
    for s in args.without_samples:
        print(f"{s}: no samples after processing: no fold (its scene still trains the other folds)", flush=True)
    for method in args.methods:
        todo = pending_folds(args, method, scenes)
        if todo:
            argv = sweep_command(method, args.dataroot, todo, args.out, list(args.extra), args.val, args.launcher)
            print("+", " ".join(shlex.quote(a) for a in argv), flush=True)
            code = _run_owned(argv)
            failed = [s for s in todo if not (args.out / method / s / "metrics.json").is_file()]
            if code != 0 or failed:
                fail(f"folds {method}/{failed or todo} failed (exit code {code}; their logs: {args.out / method})")
        out[method] = {s: json.loads((args.out / method / s / "metrics.json").read_text()) for s in scenes}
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
            if label != "MTPP":
                continue
            for key in ("lane_acc", "lane_acc_middle", *(f"minFDE_3_{t}s" for t in HORIZONS_S)):
                if f"test/{key}" in m:
                    sums[key] = sums.get(key, 0.0) + n * float(m[f"test/{key}"])
        rows[label] = {k: v / total for k, v in sums.items()} | {"samples": total}
        if label == "MTPP":
            rows[label] |= pooled_lane_choice(folds.values())
    return rows


def pooled_lane_choice(folds) -> dict[str, float]:
    """Balanced accuracy and side-lane recall over all folds' test samples, from their summed per-lane hits and
    labels (metrics.lane_choice_scores); {} where the folds' metrics lack them (not lane mode, or older runs)."""
    keys = sorted({k[len("test/lane_labels_") :] for m in folds for k in m if k.startswith("test/lane_labels_")})
    folds = list(folds)
    if not keys or not all(f"test/lane_labels_{k}" in m for m in folds for k in keys):
        return {}
    hits = [sum(float(m[f"test/lane_hits_{k}"]) for m in folds) for k in keys]
    labels = [sum(float(m[f"test/lane_labels_{k}"]) for m in folds) for k in keys]
    return lane_choice_scores(hits, labels) | {"lane_labels": labels}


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
    p.add_argument(
        "--val",
        default="train",
        choices=list(VALIDATIONS.choices),
        help="a fold's validation: its training scenes (train), or the other scene with the fewest samples held out "
        "(fewest: Trajectron++'s folds)",
    )
    p.add_argument(
        "--launcher",
        default="basic",
        choices=LAUNCHERS,
        help="Hydra launcher of the folds: basic (one after the other), joblib (parallel processes; "
        "--extra hydra.launcher.n_jobs=N), submitit_local, submitit_slurm (a cluster; hydra.launcher.* in --extra)",
    )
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
        "fold_scenes": args.fold_scenes,  # {test scene: its train/val/test scenes} (split.leave_one_scene_out)
        "table": md,
        "scenes_without_samples": args.without_samples,
        "dataroot": args.dataroot,
        "extra": list(args.extra),
        "val": args.val,
        "launcher": args.launcher,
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
    for method, rows in results.items():
        if "lane_bacc" in (r := rows["MTPP"]):
            print(
                f"lane choice of {LABELS.get(method, method)}: balanced accuracy {r['lane_bacc']:.3f}, side-lane "
                f"recall {r['lane_recall_side']:.3f} (labels left/middle/right {r['lane_labels']}), "
                f"minFDE_3@6s {r.get('minFDE_3_6s', float('nan')):.2f} m"
            )
    print(f"written to {args.out / 'crossval.json'}")


if __name__ == "__main__":
    main()
