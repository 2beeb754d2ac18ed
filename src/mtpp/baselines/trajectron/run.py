"""Train Trajectron++ (the PyPI `trajectron` package) on our training scenes and predict our test samples.

    python -m mtpp.baselines.trajectron --source synthetic --dataroot /tmp/world --out tpp.npz --epochs 1

The training loop follows the package's train.py (Adam lr 0.003 with the map-encoder group at 0.0008,
ExponentialLR 0.9999 per step, gradient value clipping 1.0, annealers stepped per iteration, node
frequency multipliers, random 15° rotation augmentation of training scenes). Prediction is its
most-likely mode: `Trajectron.predict(scene, t, ph=12, min_future_timesteps=12, z_mode=True,
gmm_mode=True, full_dist=False)` as in the official nuScenes evaluation of the "most likely" output.
"""
from __future__ import annotations

import argparse
import logging
import random
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from mtpp.baselines.trajectron import compat
from mtpp.baselines.trajectron.config import hyperparams as default_hyperparams
from mtpp.baselines.trajectron.convert import CurvatureCounter, sample_keys, scene_arrays, to_environment
from mtpp.baselines.trajectron.external import load_external_predictions, write_predictions
from mtpp.data.scene import Scene
from mtpp.data.smoothing import INPUT_MODES, LEAKY_INPUT_MODES
from mtpp.errors import ConfigError, DataError, MTPPError

log = logging.getLogger(__name__)


@dataclass
class TrainedTrajectron:
    registrar: object  # ModelRegistrar holding every parameter
    hyperparams: dict
    iterations: int = 0
    seconds: float = 0.0
    losses: list = field(default_factory=list)
    train_samples: int = 0  # size of the (frequency-multiplied) training index


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def train(scenes: list[Scene], *, epochs: int = 1, max_train_batches: int | None = None,
          batch_size: int | None = None, seed: int = 0, hyperparams: dict | None = None,
          augment: bool | None = None, smoothing: str = "filter", device: str = "cpu",
          print_every: int = 50) -> TrainedTrajectron:
    """Train on `scenes` (their vehicles); `max_train_batches` caps the iterations of each epoch."""
    tt = compat.load()
    hp = hyperparams or default_hyperparams()
    if batch_size is not None:
        hp["batch_size"] = int(batch_size)
    if augment is not None:
        hp["augment"] = bool(augment)
    seed_everything(seed)
    counter = CurvatureCounter() if hp["node_freq_mult_train"] else None
    arrays = [scene_arrays(s, smoothing=smoothing, counter=counter) for s in scenes]
    arrays = [a for a in arrays if a.nodes]
    if not arrays:
        raise DataError("Trajectron++ training: the training scenes contain no vehicle track of >= 2 keyframes")
    env = to_environment(tt, arrays, hp, augment=hp["augment"])
    dataset = tt.EnvironmentDataset(env, hp["state"], hp["pred_state"], scene_freq_mult=hp["scene_freq_mult_train"],
                                    node_freq_mult=hp["node_freq_mult_train"], hyperparams=hp,
                                    min_history_timesteps=hp["minimum_history_length"],
                                    min_future_timesteps=hp["prediction_horizon"], return_robot=True)
    loaders = {}
    n_index = 0
    for nt_ds in dataset:
        if len(nt_ds) == 0:
            continue
        n_index += len(nt_ds)
        g = torch.Generator().manual_seed(seed)
        loaders[nt_ds.node_type] = torch.utils.data.DataLoader(nt_ds, collate_fn=tt.collate, batch_size=hp["batch_size"],
                                                               shuffle=True, num_workers=0, generator=g)
    if not loaders:
        raise DataError(f"Trajectron++ training: no vehicle has {hp['minimum_history_length']} past and "
                        f"{hp['prediction_horizon']} future keyframes in the {len(arrays)} training scenes")
    registrar = tt.ModelRegistrar(None, device)
    model = tt.Trajectron(registrar, hp, None, device)
    model.set_environment(env)
    model.set_annealing_params()
    optimizers, schedulers = {}, {}
    for node_type in loaders:
        groups = [{"params": list(registrar.get_all_but_name_match("map_encoder").parameters())}]
        map_params = list(registrar.get_name_match("map_encoder").parameters())
        if map_params:
            groups.append({"params": map_params, "lr": 0.0008})
        optimizers[node_type] = torch.optim.Adam(groups, lr=hp["learning_rate"])
        gamma = hp["learning_decay_rate"] if hp["learning_rate_style"] == "exp" else 1.0
        schedulers[node_type] = torch.optim.lr_scheduler.ExponentialLR(optimizers[node_type], gamma=gamma)
    result = TrainedTrajectron(registrar, hp, train_samples=n_index)
    t0 = time.perf_counter()
    it = 0
    for epoch in range(1, epochs + 1):
        dataset.augment = hp["augment"]
        for node_type, loader in loaders.items():
            for b, batch in enumerate(loader):
                if max_train_batches is not None and b >= max_train_batches:
                    break
                model.set_curr_iter(it)
                model.step_annealers(node_type)
                optimizers[node_type].zero_grad()
                loss = model.train_loss(batch, node_type)
                if not torch.isfinite(loss):
                    from mtpp.errors import TrainingError
                    raise TrainingError(f"Trajectron++ training: non-finite loss at epoch {epoch} iteration {it}")
                loss.backward()
                if hp["grad_clip"] is not None:
                    torch.nn.utils.clip_grad_value_(registrar.parameters(), hp["grad_clip"])
                optimizers[node_type].step()
                schedulers[node_type].step()
                result.losses.append(float(loss.item()))
                it += 1
                if print_every and it % print_every == 0:
                    log.info("epoch %d iter %d loss %.3f (%.1f s)", epoch, it, result.losses[-1], time.perf_counter() - t0)
        dataset.augment = False
    result.iterations = it
    result.seconds = time.perf_counter() - t0
    return result


def save_model(trained: TrainedTrajectron, path: str | Path) -> Path:
    """Parameters + hyperparameters (a plain state dict, loadable with weights_only=True)."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    torch.save({"state_dict": trained.registrar.model_dict.state_dict(), "hyperparams": trained.hyperparams,
                "iterations": trained.iterations}, p)
    return p


def _bind(trained_or_path, env, device: str = "cpu"):
    """A Trajectron over `env` with the trained parameters (a fresh model sharing/loading the registrar)."""
    tt = compat.load()
    if isinstance(trained_or_path, TrainedTrajectron):
        model = tt.Trajectron(trained_or_path.registrar, trained_or_path.hyperparams, None, device)
        model.set_environment(env)
        model.set_annealing_params()
        return model, trained_or_path.hyperparams
    ckpt = torch.load(trained_or_path, map_location=device, weights_only=True)
    hp = ckpt["hyperparams"]
    registrar = tt.ModelRegistrar(None, device)
    model = tt.Trajectron(registrar, hp, None, device)
    model.set_environment(env)  # creates every module in the registrar
    model.set_annealing_params()
    missing, unexpected = registrar.model_dict.load_state_dict(ckpt["state_dict"], strict=False)
    if missing or unexpected:
        raise DataError(f"{trained_or_path}: checkpoint does not match the model "
                        f"(missing {missing[:1]}, unexpected {unexpected[:1]})")
    return model, hp


@torch.no_grad()
def predict(trained, scenes: list[Scene], samples: dict[str, list[tuple[str, int]]] | None = None, *,
            smoothing: str = "filter", device: str = "cpu") -> dict[str, np.ndarray]:
    """Most-likely path of each requested sample, in world coordinates.

    samples: scene name -> [(instance, keyframe)]; default: every `sample_keys` window of each scene.
    Returns our predictions arrays (scene, instance, keyframe, paths (N,1,ph,2), probs (N,1)) plus
    `missing` (list of keys Trajectron++ could not predict)."""
    tt = compat.load()
    hp = trained.hyperparams if isinstance(trained, TrainedTrajectron) else torch.load(trained, weights_only=True)["hyperparams"]
    ph = hp["prediction_horizon"]
    if samples is None:
        samples = {s.name: sample_keys(s, 4, ph) for s in scenes}
    by_name = {s.name: s for s in scenes}
    unknown = [n for n in samples if n not in by_name]
    if unknown:
        raise DataError(f"requested samples name scene {unknown[0]!r}, which is not among the {len(scenes)} loaded scenes")
    arrays = [scene_arrays(by_name[n], smoothing=smoothing) for n in samples if samples[n]]
    arrays = [a for a in arrays if a.nodes]
    out = {"scene": [], "instance": [], "keyframe": [], "paths": []}
    missing = []
    if arrays:
        env = to_environment(tt, arrays, hp, augment=False)
        model, _ = _bind(trained, env, device)
        for scene in env.scenes:
            wanted = set(samples[scene.name])
            ts = np.array(sorted({t for _i, t in wanted}))
            preds = model.predict(scene, ts, ph, num_samples=1, min_future_timesteps=ph, min_history_timesteps=1,
                                  z_mode=True, gmm_mode=True, full_dist=False, all_z_sep=False)
            got = {}
            for t, nodes in preds.items():
                for node, p in nodes.items():
                    key = (node.instance, int(t))
                    if key in wanted:
                        got[key] = p[0, 0] + scene.offset  # (ph, 2) world
            for key in sorted(wanted):
                if key in got:
                    out["scene"].append(scene.name)
                    out["instance"].append(key[0])
                    out["keyframe"].append(key[1])
                    out["paths"].append(got[key][None])
                else:
                    missing.append((scene.name, *key))
    for n in samples:
        if samples[n] and n not in {a.name for a in arrays}:
            missing += [(n, *k) for k in samples[n]]
    n = len(out["paths"])
    return {"scene": np.asarray(out["scene"], dtype=str), "instance": np.asarray(out["instance"], dtype=str),
            "keyframe": np.asarray(out["keyframe"], dtype=np.int64),
            "paths": np.asarray(out["paths"], dtype=np.float64).reshape(n, 1, ph, 2),
            "probs": np.ones((n, 1)), "missing": missing}


def constant_velocity_paths(scenes: list[Scene], pred: dict, steps: int, smoothing: str = "filter") -> tuple[np.ndarray, np.ndarray]:
    """(CV prediction from the same input positions, raw annotated ground truth) (N, steps, 2) world, for the
    sanity print. The scored numbers come from `mtpp.compare` on MTPP's samples, not from this."""
    from mtpp.data.smoothing import input_positions

    by_name = {s.name: s for s in scenes}
    cache: dict = {}
    cv, gt = [], []
    for sc, inst, t in zip(pred["scene"], pred["instance"], pred["keyframe"]):
        tr = by_name[sc].tracks[inst]
        if (sc, inst) not in cache:
            fin = tr.valid & np.isfinite(tr.xy).all(1)
            cache[(sc, inst)] = input_positions(tr.xy, fin, by_name[sc].dt, smoothing)
        xy = cache[(sc, inst)]
        v = xy[t] - xy[t - 1]
        cv.append(xy[t] + v * np.arange(1, steps + 1)[:, None])
        gt.append(np.asarray(tr.xy, np.float64)[t + 1:t + 1 + steps])
    return np.asarray(cv).reshape(-1, steps, 2), np.asarray(gt).reshape(-1, steps, 2)


# ----------------------------------------------------------------------------- CLI

def load_source_scenes(source: str, dataroot: str, version: str | None, world_scenes: int, world_seed: int) -> list[Scene]:
    if source == "synthetic":
        root = Path(dataroot)
        version = version or "v1.0-trainval"
        if not (root / version).is_dir():
            from mtpp.sources.world import generate_world

            print(f"generating a synthetic world of {world_scenes} scenes (seed {world_seed}) in {root}", flush=True)
            generate_world(root, scenes=world_scenes, seed=world_seed, version=version)
        from mtpp.sources import NuScenesSource

        src = NuScenesSource(root, version)
    elif source == "nuscenes":
        from mtpp.sources import NuScenesSource

        src = NuScenesSource(dataroot, version or "v1.0-trainval")
    elif source == "scenarionet":
        from mtpp.sources.scenarionet import ScenarioNetSource

        src = ScenarioNetSource(dataroot)
    else:
        raise ConfigError(f"--source must be synthetic, nuscenes or scenarionet, got {source!r}")
    return list(src.scenes())


def _requested(path: str | None, scenes: list[Scene]) -> dict | None:
    if path is None:
        return None
    with np.load(path, allow_pickle=False) as z:
        for k in ("scene", "instance", "keyframe"):
            if k not in z.files:
                raise DataError(f"{path}: missing key {k!r} (a samples file needs scene, instance, keyframe)")
        keys = list(zip(z["scene"].astype(str).tolist(), z["instance"].astype(str).tolist(), z["keyframe"].astype(int).tolist()))
    names = {s.name for s in scenes}
    out: dict = {}
    for sc, inst, t in keys:
        if sc in names:
            out.setdefault(sc, []).append((inst, int(t)))
    return out


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m mtpp.baselines.trajectron",
                                description="Train Trajectron++ (PyPI `trajectron`) on our split and write its "
                                            "most-likely predictions of our test samples (or import external ones).")
    p.add_argument("--source", choices=("synthetic", "nuscenes", "scenarionet"), default="synthetic")
    p.add_argument("--dataroot", required=False, help="nuScenes dataroot / ScenarioNet folder / synthetic world folder")
    p.add_argument("--version", default=None, help="nuScenes version folder (default v1.0-trainval)")
    p.add_argument("--out", required=True, help="predictions .npz to write (our format)")
    p.add_argument("--epochs", type=int, default=1)
    p.add_argument("--max-train-batches", type=int, default=None, help="cap on iterations per epoch")
    p.add_argument("--batch-size", type=int, default=None, help="default: 256 (official)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--split-seed", type=int, default=0, help="seed of random_split (0.8, 0.1, 0.1)")
    p.add_argument("--eval-split", choices=("test", "val"), default="test")
    p.add_argument("--samples", default=None, help="npz with scene/instance/keyframe to predict (default: all windows)")
    p.add_argument("--no-augment", action="store_true", help="turn off the 15° rotation augmentation")
    p.add_argument("--smoothing", choices=INPUT_MODES, default="filter",
                   help="input positions, as data.process.smoothing: filter (causal, default) | none | track (leaks the future)")
    p.add_argument("--max-history", type=int, default=None,
                   help="maximum_history_length in keyframes (default 4: MTPP's 2 s; the official config has 8)")
    p.add_argument("--save-model", default=None, help="write the trained parameters here (.pt)")
    p.add_argument("--world-scenes", type=int, default=60, help="synthetic: scenes to generate if dataroot is empty")
    p.add_argument("--world-seed", type=int, default=0)
    p.add_argument("--import", dest="import_path", default=None,
                   help="instead of training: validate external Trajectron++ predictions (npz/JSON) and write them to --out")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    try:
        if args.import_path:
            pred = load_external_predictions(args.import_path)
            write_predictions(args.out, pred["scene"], pred["instance"], pred["keyframe"], pred["paths"], pred["probs"])
            print(f"imported {len(pred['paths'])} external predictions from {args.import_path} -> {args.out}")
            return 0
        if args.smoothing in LEAKY_INPUT_MODES:
            log.warning("--smoothing %s smooths whole tracks: the inputs see the future", args.smoothing)
        if not args.dataroot:
            raise ConfigError("--dataroot is required")
        compat.load()  # fail early with the install hint
        t0 = time.perf_counter()
        scenes = load_source_scenes(args.source, args.dataroot, args.version, args.world_scenes, args.world_seed)
        from mtpp.data.split import random_split

        split = random_split([s.name for s in scenes], (0.8, 0.1, 0.1), seed=args.split_seed)
        train_scenes = [s for s in scenes if s.name in set(split["train"])]
        eval_scenes = [s for s in scenes if s.name in set(split[args.eval_split])]
        print(f"loaded {len(scenes)} scenes from {args.source} in {time.perf_counter() - t0:.1f} s; "
              f"train {len(train_scenes)}, {args.eval_split} {len(eval_scenes)} (random_split seed {args.split_seed})", flush=True)
        hp = default_hyperparams()
        if args.max_history is not None:
            hp["maximum_history_length"] = args.max_history
        trained = train(train_scenes, epochs=args.epochs, max_train_batches=args.max_train_batches,
                        batch_size=args.batch_size, seed=args.seed, hyperparams=hp, augment=not args.no_augment,
                        smoothing=args.smoothing)
        print(f"trained Trajectron++ (int_ee config, ph {hp['prediction_horizon']}, max history "
              f"{hp['maximum_history_length']}) on {trained.train_samples} indexed node-timesteps of "
              f"{len(train_scenes)} scenes: {trained.iterations} iterations, batch {hp['batch_size']}, "
              f"{trained.seconds:.1f} s, last loss {trained.losses[-1]:.3f}", flush=True)
        if args.save_model:
            save_model(trained, args.save_model)
        t1 = time.perf_counter()
        pred = predict(trained, eval_scenes, _requested(args.samples, eval_scenes), smoothing=args.smoothing)
        n = len(pred["paths"])
        write_predictions(args.out, pred["scene"], pred["instance"], pred["keyframe"], pred["paths"], pred["probs"])
        msg = f"predicted {n} samples of {len(eval_scenes)} {args.eval_split} scenes in {time.perf_counter() - t1:.1f} s -> {args.out}"
        if pred["missing"]:
            msg += f" ({len(pred['missing'])} requested samples could not be predicted, e.g. {pred['missing'][0]})"
        print(msg)
        if n:
            cv, gt = constant_velocity_paths(eval_scenes, pred, hp["prediction_horizon"], smoothing=args.smoothing)
            d = np.linalg.norm(pred["paths"][:, 0] - gt, axis=-1)
            dcv = np.linalg.norm(cv - gt, axis=-1)
            print(f"sanity on all {n} windows (vs raw annotations; score with mtpp.compare on MTPP's samples): Trajectron++ ADE {d.mean():.2f} m FDE {d[:, -1].mean():.2f} m; "
                  f"constant velocity ADE {dcv.mean():.2f} m FDE {dcv[:, -1].mean():.2f} m")
        print(f"total {time.perf_counter() - t0:.1f} s")
        return 0
    except (MTPPError, compat.TrajectronUnavailable) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
