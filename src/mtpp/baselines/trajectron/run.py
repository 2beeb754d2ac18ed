"""`python -m mtpp.baselines.trajectron`: train Trajectron++ (PyPI `trajectron`) on MTPP's samples, predict them,
cross-validate over scenes, or import predictions made elsewhere.

    python -m mtpp.baselines.trajectron train --run-dir outputs/tpp experiment=quick          # to a plateau, then
                                                                  # outputs/tpp/predictions.npz of the test split
    python -m mtpp.baselines.trajectron train --run-dir outputs/tpp --resume                  # go on from last.pt
    python -m mtpp.baselines.trajectron predict --run-dir outputs/tpp --out real.npz \
        data=scenarionet data.dataroot=DIR 'data.split.ratios=[0,0,1]'
    python -m mtpp.baselines.trajectron crossval --run-dir outputs/tpp-real \
        data=scenarionet data.dataroot=DIR 'data.split.ratios=[0,0,1]'
    python -m mtpp.baselines.trajectron import ext.json --out tpp.npz

The trailing `key=value` arguments are the Hydra overrides `train.py`, `eval.py` and `mtpp.compare` take; they pick
the data, its processing and split, so the samples are MTPP's own (`mtpp.baselines.trajectron.shared_samples`).
The predictions file has eval.py's format and is scored by `mtpp.compare` like any other method. Hyperparameters
are the official nuScenes `int_ee` ones (`config.py`), with MTPP's 2 s history (`--max-history 8`: the official 4 s);
`--map` gives `int_ee_me`, the same plus a CNN over a raster of our map (`scene_map.py`). The run's trajectron.json
records it, and `predict` and `--resume` use what the training used.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from pathlib import Path

import numpy as np

from mtpp.baselines.trajectron import compat
from mtpp.baselines.trajectron.config import hyperparams as default_hyperparams
from mtpp.baselines.trajectron.external import load_external_predictions, write_predictions
from mtpp.baselines.trajectron.scene_map import map_summary
from mtpp.errors import ConfigError, MTPPError

log = logging.getLogger("mtpp.trajectron")

SUMMARY = "trajectron.json"


def _hp(args) -> dict:
    hp = default_hyperparams(map=bool(args.map))
    if args.max_history is not None:
        hp["maximum_history_length"] = int(args.max_history)
    hp["batch_size"] = int(args.batch_size)
    hp["augment"] = not args.no_augment
    hp["node_freq_mult_train"] = bool(args.node_freq_mult)
    return hp


def _fit_config(args):
    from mtpp.baselines.trajectron.fit import FitConfig

    return FitConfig(
        batch_size=args.batch_size,
        max_iters=args.max_iters,
        max_minutes=args.max_minutes,
        val_every=args.val_every,
        patience=args.patience,
        min_delta=args.min_delta,
        min_iters=args.min_iters,
        seed=args.seed,
        augment=not args.no_augment,
        node_freq_mult=args.node_freq_mult,
        threads=args.threads,
        device=args.device,
        init_from=args.init_from,
    )


def _saved_map(run_dir: Path) -> bool:
    f = run_dir / SUMMARY
    return bool(json.loads(f.read_text()).get("map")) if f.is_file() else False


def _check_map(ckpt: Path, hp: dict, what: str) -> None:
    """A checkpoint of the other configuration (with / without --map) for `what` is refused in one line."""
    from mtpp.baselines.trajectron.fit import read_checkpoint

    theirs = bool(read_checkpoint(ckpt)["hyperparams"].get("use_map_encoding"))
    if theirs != bool(hp["use_map_encoding"]):
        ours = "with" if hp["use_map_encoding"] else "without"
        raise ConfigError(f"{what}: {ckpt} was trained {'with' if theirs else 'without'} --map, this run {ours} it")


def _write(out: Path, index, paths: np.ndarray) -> int:
    keys = [it.key for it in index.items]
    write_predictions(out, [k[0] for k in keys], [k[1] for k in keys], [k[2] for k in keys], paths[:, None])
    return len(keys)


def _summary(run_dir: Path, body: dict) -> dict:
    from mtpp.cli import provenance
    from mtpp.fsutil import write_json_atomic

    body = {**body, **provenance()}
    write_json_atomic(run_dir / SUMMARY, body)
    return body


def _overrides(args, run_dir: Path) -> list[str]:
    """The data overrides of this call, or, without any, those the run folder was trained with."""
    if args.overrides:
        return list(args.overrides)
    f = run_dir / SUMMARY
    return list(json.loads(f.read_text()).get("overrides", [])) if f.is_file() else []


def _index(tt, samples, split_samples, hp, **kw):
    from mtpp.baselines.trajectron.dataset import SampleIndex

    return SampleIndex(tt, samples, split_samples, hp, **kw)


def cmd_train(args) -> int:
    from mtpp.baselines.trajectron.fit import fit, load_model, most_likely
    from mtpp.baselines.trajectron.shared_samples import load_samples

    tt = compat.load()
    run_dir = Path(args.run_dir)
    overrides = list(args.overrides)
    if args.resume:
        if not (run_dir / "checkpoints" / "last.pt").is_file():
            raise ConfigError(
                f"--resume but {run_dir / 'checkpoints' / 'last.pt'} does not exist: train into this run folder first"
            )
        saved = _overrides(argparse.Namespace(overrides=[]), run_dir)
        if overrides and overrides != saved:
            raise ConfigError(
                f"--resume in {run_dir}: that run was trained with the data overrides {saved}, "
                f"not {overrides} (leave them out to reuse the run's own)"
            )
        overrides = saved
        if args.map and not _saved_map(run_dir):
            raise ConfigError(f"--resume --map in {run_dir}: that run was trained without --map")
        args.map = _saved_map(run_dir)
    hp = _hp(args)
    if args.init_from:
        _check_map(Path(args.init_from), hp, "--init-from")
    if not args.resume:  # written first, so that a killed run can be resumed with its own data
        _summary(run_dir, {"overrides": overrides, "map": map_summary(hp), "running": True})
    samples = load_samples(overrides)
    train_index = _index(
        tt, samples, samples.splits["train"], hp, augment=hp["augment"], node_freq_mult=args.node_freq_mult
    )
    val_index = _index(tt, samples, samples.splits["val"], hp)
    print(
        f"Trajectron++ on MTPP's samples: {len(samples.splits['train'])} train ({len(train_index)} items"
        f"{' with the frequency multiplier' if args.node_freq_mult else ''}), {len(samples.splits['val'])} val, "
        f"{len(samples.splits['test'])} test; batch {args.batch_size}, history {hp['maximum_history_length']} steps"
        f"{'; int_ee_me (map)' if hp['use_map_encoding'] else '; int_ee (no map)'}",
        flush=True,
    )
    summary = fit(train_index, val_index, _fit_config(args), run_dir, resume=args.resume)
    out = {
        "overrides": overrides,
        "map": map_summary(hp),
        **samples.choices,
        **summary,
        "test_samples": len(samples.splits["test"]),
    }
    if not args.no_predict and len(samples.splits["test"]):
        test_index = _index(tt, samples, samples.splits["test"], hp)
        model, _ = load_model(tt, test_index.env, run_dir / "checkpoints" / "best.pt", args.device)
        t0 = time.perf_counter()
        n = _write(run_dir / "predictions.npz", test_index, most_likely(model, test_index))
        out.update(
            predictions=str(run_dir / "predictions.npz"),
            predicted=n,
            predict_seconds=round(time.perf_counter() - t0, 1),
        )
    _summary(run_dir, out)
    print(
        f"trained {summary['iterations']} iterations in {summary['seconds'] / 60:.1f} min ({summary['stopped']}, "
        f"{summary['threads']} threads, {summary['device']}); best val NLL {summary['best_val_nll']:.3f} at iteration "
        f"{summary['best_iteration']}; last train loss {summary['last']['train_loss']:.3f}, val NLL "
        f"{summary['last']['val_nll']:.3f}, val FDE@6s {summary['last']['val_FDE_6s']:.2f} m"
        + (f"; {out['predicted']} test predictions -> {out['predictions']}" if "predicted" in out else "")
    )
    return 0


def cmd_predict(args) -> int:
    from mtpp.baselines.trajectron.fit import load_model, most_likely, read_checkpoint
    from mtpp.baselines.trajectron.shared_samples import load_samples

    tt = compat.load()
    run_dir = Path(args.run_dir)
    ckpt = Path(args.ckpt) if args.ckpt else run_dir / "checkpoints" / "best.pt"
    if not ckpt.is_file():
        raise ConfigError(f"{ckpt}: no Trajectron++ checkpoint (train one with `train --run-dir {run_dir}`)")
    samples = load_samples(_overrides(args, run_dir), splits=(args.split,))
    hp = read_checkpoint(ckpt)["hyperparams"]  # with use_map_encoding: the map, as in training
    if args.map and not hp["use_map_encoding"]:
        raise ConfigError(f"--map: {ckpt} was trained without a map (train with --map)")
    index = _index(tt, samples, samples.splits[args.split], hp)
    model, _ = load_model(tt, index.env, ckpt, args.device)
    t0 = time.perf_counter()
    n = _write(Path(args.out), index, most_likely(model, index))
    from mtpp.cli import provenance
    from mtpp.fsutil import write_json_atomic

    trained = run_dir / SUMMARY
    write_json_atomic(
        Path(args.out).with_suffix(".json"),
        {  # how these predictions were made (read by mtpp.report)
            "ckpt": str(ckpt),
            "overrides": samples.overrides,
            "split": args.split,
            "map": map_summary(hp),
            "predicted": n,
            **samples.choices,
            "predict_seconds": round(time.perf_counter() - t0, 1),
            **provenance(),
            "trained": json.loads(trained.read_text()) if trained.is_file() else {},
        },
    )
    with_map = " and its map" if hp["use_map_encoding"] else ""
    print(f"predicted {n} {args.split} samples with {ckpt}{with_map} -> {args.out}")
    return 0


def cmd_crossval(args) -> int:
    from mtpp.baselines.trajectron.fit import fit, load_model, most_likely
    from mtpp.baselines.trajectron.shared_samples import leave_one_scene_out, load_samples

    tt = compat.load()
    run_dir = Path(args.run_dir)
    samples = load_samples(list(args.overrides), splits=(args.split,))
    pool = samples.splits[args.split]
    hp = _hp(args)
    if args.init_from:
        _check_map(Path(args.init_from), hp, "--init-from")
    folds, paths, keys = [], [], []
    for test, val, train in leave_one_scene_out(pool):
        fold_dir = run_dir / f"fold-{test}"
        tr = _index(tt, samples, pool.subset(set(train)), hp, augment=hp["augment"], node_freq_mult=args.node_freq_mult)
        va, te = _index(tt, samples, pool.subset({val}), hp), _index(tt, samples, pool.subset({test}), hp)
        print(f"fold test={test} val={val}: {len(tr)} train items, {len(va)} val, {len(te)} test", flush=True)
        last = fold_dir / "checkpoints" / "last.pt"
        if args.resume and last.is_file():
            _check_map(last, hp, "--resume")
        s = fit(tr, va, _fit_config(args), fold_dir, resume=args.resume and last.is_file())
        model, _ = load_model(tt, te.env, fold_dir / "checkpoints" / "best.pt", args.device)
        paths.append(most_likely(model, te))
        keys += te.items
        folds.append(
            {
                "test": test,
                "val": val,
                "train": train,
                **{
                    k: s[k]
                    for k in (
                        "iterations",
                        "seconds",
                        "stopped",
                        "best_iteration",
                        "best_val_nll",
                        "train_samples",
                        "val_samples",
                    )
                },
                "last_train_loss": s["last"]["train_loss"],
                "last_val_nll": s["last"]["val_nll"],
                "test_samples": len(te),
            }
        )
    out = Path(args.out) if args.out else run_dir / "predictions.npz"
    allp = np.concatenate(paths)
    write_predictions(out, [i.key[0] for i in keys], [i.key[1] for i in keys], [i.key[2] for i in keys], allp[:, None])
    total = {"iterations": sum(f["iterations"] for f in folds), "seconds": round(sum(f["seconds"] for f in folds), 1)}
    _summary(
        run_dir,
        {
            "overrides": list(args.overrides),
            "map": map_summary(hp),
            **samples.choices,
            "folds": folds,
            **total,
            "device": args.device,
            "threads": _threads(),
            "fit": vars(_fit_config(args)),
            "predictions": str(out),
            "predicted": len(keys),
        },
    )
    print(
        f"leave-one-scene-out over {len(folds)} scenes: {total['iterations']} iterations in "
        f"{total['seconds'] / 60:.1f} min; {len(keys)} pooled predictions -> {out}"
    )
    return 0


def _threads() -> int:
    import torch

    return torch.get_num_threads()


def cmd_import(args) -> int:
    pred = load_external_predictions(args.file)
    write_predictions(args.out, pred["scene"], pred["instance"], pred["keyframe"], pred["paths"], pred["probs"])
    print(f"imported {len(pred['paths'])} external predictions from {args.file} -> {args.out}")
    return 0


def _training_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("training (FitConfig)")
    g.add_argument("--batch-size", type=int, default=256, help="samples per iteration (official 256)")
    g.add_argument("--max-iters", type=int, default=20000, help="hard cap on iterations")
    g.add_argument("--max-minutes", type=float, default=None, help="hard cap on training wall time")
    g.add_argument("--val-every", type=int, default=100, help="iterations between validations / last.pt")
    g.add_argument("--patience", type=int, default=5, help="validations without improvement that end training")
    g.add_argument("--min-delta", type=float, default=0.005, help="relative val-NLL improvement that counts")
    g.add_argument("--min-iters", type=int, default=800, help="no plateau stop before this iteration")
    g.add_argument("--seed", type=int, default=0)
    g.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    g.add_argument("--no-augment", action="store_true", help="no random 15° rotation of training scenes")
    g.add_argument(
        "--node-freq-mult",
        action="store_true",
        help="the official curvature-based node frequency multiplier (off: each MTPP sample once)",
    )
    g.add_argument(
        "--max-history", type=int, default=None, help="history keyframes (default 4 = MTPP's 2 s; official 8)"
    )
    g.add_argument("--resume", action="store_true", help="continue from <run-dir>/checkpoints/last.pt")
    g.add_argument(
        "--init-from",
        default=None,
        help="start from the weights of this Trajectron++ checkpoint (e.g. a synthetic run's checkpoints/best.pt), "
        "with a fresh optimiser: pre-train on the world, fine-tune here",
    )


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m mtpp.baselines.trajectron",
        description=__doc__.split("\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=__doc__,
    )
    sub = p.add_subparsers(dest="command", required=True)
    for name, fn, helptext in (
        ("train", cmd_train, "train on the train split, validate on val, predict test"),
        ("predict", cmd_predict, "predict a split with a trained checkpoint"),
        ("crossval", cmd_crossval, "leave-one-scene-out over the scenes of a split"),
    ):
        s = sub.add_parser(name, help=helptext)
        s.set_defaults(fn=fn)
        s.add_argument(
            "--run-dir", required=True, help="run folder: checkpoints/, curve.csv, val_curve.csv, tb/, trajectron.json"
        )
        s.add_argument("--device", default="cpu", help="cpu | cuda")
        s.add_argument(
            "--map",
            action="store_true",
            help="int_ee_me: encode a raster of our map (drivable area, lane edges, centrelines at 3 px/m); "
            "predict and --resume take it from the run, so it is only a check there",
        )
        if name in ("train", "crossval"):
            _training_options(s)
        if name == "train":
            s.add_argument("--no-predict", action="store_true", help="do not predict the test split after training")
        if name in ("predict", "crossval"):
            s.add_argument("--split", default="test", choices=("train", "val", "test"))
            s.add_argument("--out", required=name == "predict", help="predictions .npz to write")
        if name == "predict":
            s.add_argument("--ckpt", default=None, help="checkpoint (default <run-dir>/checkpoints/best.pt)")
    s = sub.add_parser("import", help="validate external predictions (npz / JSON) and write our format")
    s.set_defaults(fn=cmd_import)
    s.add_argument("file")
    s.add_argument("--out", required=True)
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args, extra = parser.parse_known_args(argv)
    bad = [a for a in extra if a.startswith("-") or "=" not in a]
    if bad:
        parser.error(f"unrecognized arguments: {' '.join(bad)} (data overrides are key=value)")
    if extra and args.command == "import":
        parser.error(f"import takes no data overrides, got {' '.join(extra)}")
    args.overrides = extra  # Hydra overrides of the data, as for train.py (experiment=quick ...)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    try:
        if getattr(args, "max_iters", 1) < 1:
            raise ConfigError(
                f"--max-iters {args.max_iters} trains nothing, and the untrained model's predictions would be "
                f"written as Trajectron++'s; give --max-iters >= 1"
            )
        return args.fn(args)
    except (MTPPError, compat.TrajectronUnavailable) as e:
        print(f"mtpp: error: {' '.join(str(e).split())}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
