"""Train Trajectron++ on MTPP's samples to a validation-loss plateau, with a learning curve, checkpoints and resume.

The optimisation is the package's train.py for one node type: Adam (lr 0.003), ExponentialLR 0.9999 per step,
gradient value clipping 1.0, the KL / temperature / logit-clip annealers stepped per iteration. The loss is its
ELBO with k = 1 (the official minimum: each training sample is decoded under all K = 25 latent modes, which is
the exact ELBO of the discrete latent, so there is no cheaper sampling to choose). Every `val_every` iterations
the validation NLL (`eval_loss`, the package's own evaluation loss) and the ADE/FDE of the most likely path on
MTPP's validation samples are logged to `curve.csv` (and TensorBoard under `tb/`); `best.pt` keeps the lowest
validation NLL, `last.pt` everything a resume needs. Training stops at a plateau: `patience` validations in a row
without a relative improvement of `min_delta`, after `min_iters` (the annealers settle by ~800 iterations), or at
`max_iters` / `max_minutes`. This is the rule MTPP's experiment=budget runs under (mtpp.callbacks.PlateauStopping,
docs/training-budget.md); both write val FDE@6s against the training wall clock as `val_curve.csv` (and the
TensorBoard scalar mtpp.callbacks.CURVE_TAG), and the summary's `stop/` entries are metrics.json's.
"""

from __future__ import annotations

import csv
import logging
import math
import pickle
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from mtpp.baselines.trajectron import compat
from mtpp.baselines.trajectron.dataset import SampleIndex, TrajectronDataset
from mtpp.callbacks import CURVE_TAG, VAL_CURVE, write_val_curve
from mtpp.errors import ConfigError, TrainingError

log = logging.getLogger(__name__)

CURVE_FIELDS = ("iteration", "epoch", "seconds", "train_loss", "val_nll", "val_ADE", "val_FDE_6s", "lr", "kl_weight")


@dataclass
class FitConfig:
    batch_size: int = 256  # samples per iteration (official 256)
    max_iters: int = 20000  # hard cap on iterations
    max_minutes: float | None = None  # hard cap on training wall time (resumes add up)
    val_every: int = 100  # iterations between validations (and last.pt)
    patience: int = 5  # validations without improvement that end training
    min_delta: float = 0.005  # relative improvement of the validation NLL that counts
    min_iters: int = 800  # no plateau stop before this many iterations
    seed: int = 0  # batch order, augmentation draws, initialisation
    augment: bool = True  # official random 15° rotation of training scenes
    node_freq_mult: bool = False  # official curvature-based node frequency multiplier
    threads: int | None = None  # torch.set_num_threads (None: torch's default)
    device: str = "cpu"
    init_from: str | None = None  # a Trajectron++ checkpoint whose weights the training starts from (fine-tuning)


def batches(n: int, batch_size: int, seed: int, epoch: int) -> list[np.ndarray]:
    """Shuffled item indices of one epoch, a function of (seed, epoch) only."""
    order = np.random.default_rng([seed, epoch, 1]).permutation(n)
    return [order[i : i + batch_size] for i in range(0, n, batch_size)]


def build_model(tt, env, hp: dict, device: str):
    registrar = tt.ModelRegistrar(None, device)
    model = tt.Trajectron(registrar, hp, None, device)
    model.set_environment(env)  # creates every module in the registrar
    model.set_annealing_params()
    return model, registrar


def make_optimizer(registrar, hp: dict):
    groups = [{"params": list(registrar.get_all_but_name_match("map_encoder").parameters())}]
    map_params = list(registrar.get_name_match("map_encoder").parameters())
    if map_params:
        groups.append({"params": map_params, "lr": 0.0008})
    opt = torch.optim.Adam(groups, lr=hp["learning_rate"])
    gamma = hp["learning_decay_rate"] if hp["learning_rate_style"] == "exp" else 1.0
    return opt, torch.optim.lr_scheduler.ExponentialLR(opt, gamma=gamma)


@torch.no_grad()
def most_likely(model, index: SampleIndex, batch_size: int = 256) -> np.ndarray:
    """(N, T, 2) world-coordinate most likely path of every item (z mode, GMM mode: the official "most likely")."""
    tt, nt = index.tt, index.node_type
    ds = TrajectronDataset(index)
    node_model = model.node_models_dict[nt]
    out = []
    for b in range(0, len(ds), batch_size):
        ids = range(b, min(b + batch_size, len(ds)))
        (fhi, x, _y, x_st, _y_st, nb, nb_edge, robot, maps) = tt.collate([ds[i] for i in ids])  # maps (B, 3, 100, 100)
        pred = node_model.predict(
            inputs=x.to(model.device),
            inputs_st=x_st.to(model.device),
            first_history_indices=fhi,
            neighbors=nb,
            neighbors_edge_value=nb_edge,
            robot=robot,
            map=None if maps is None else maps.to(model.device),  # None without use_map_encoding
            prediction_horizon=index.hp["prediction_horizon"],
            num_samples=1,
            z_mode=True,
            gmm_mode=True,
            full_dist=False,
        )  # (1, B, T, 2)
        offsets = np.stack([index.env.scenes[index.items[i].scene].offset for i in ids])  # (B, 2)
        out.append(pred[0].cpu().numpy().astype(np.float64) + offsets[:, None])
    return np.concatenate(out) if out else np.zeros((0, index.hp["prediction_horizon"], 2))


@torch.no_grad()
def validate(model, registrar, index: SampleIndex, batch_size: int) -> dict[str, float]:
    """Validation NLL (sample-weighted mean of eval_loss) and ADE / FDE@6 s of the most likely path (m)."""
    registrar.model_dict.eval()
    ds = TrajectronDataset(index)
    nll, n = 0.0, 0
    for b in range(0, len(ds), batch_size):
        ids = list(range(b, min(b + batch_size, len(ds))))
        nll += float(model.eval_loss(index.tt.collate([ds[i] for i in ids]), index.node_type)) * len(ids)
        n += len(ids)
    paths = most_likely(model, index, batch_size)
    target = np.stack([it.target + index.env.scenes[it.scene].offset for it in index.items])
    d = np.linalg.norm(paths - target, axis=-1)  # (N, T)
    registrar.model_dict.train()
    return {"val_nll": nll / max(n, 1), "val_ADE": float(d.mean()), "val_FDE_6s": float(d[:, -1].mean())}


def _state(registrar, opt, sched, it, epoch, batch, seconds, best, wait, cfg, hp, stopped=None) -> dict:
    return {
        "state_dict": registrar.model_dict.state_dict(),
        "hyperparams": hp,
        "iteration": it,
        "epoch": epoch,
        "batch": batch,
        "seconds": seconds,
        "best": best,
        "wait": wait,
        "optimizer": opt.state_dict(),
        "scheduler": sched.state_dict(),
        "torch_rng": torch.get_rng_state(),
        "fit": asdict(cfg),
        "stopped": stopped,
    }


def _save(obj: dict, path: Path) -> None:
    tmp = path.with_suffix(".tmp")
    torch.save(obj, tmp)
    tmp.replace(path)


def fit(
    train_index: SampleIndex,
    val_index: SampleIndex,
    cfg: FitConfig,
    run_dir: Path,
    *,
    resume: bool = False,
    on_validation=None,
) -> dict:
    """Train in `run_dir` (curve.csv, tb/, checkpoints/{best,last}.pt); returns the summary of the run."""
    tt, hp = train_index.tt, train_index.hp
    run_dir = Path(run_dir)
    ckpt_dir = run_dir / "checkpoints"
    ckpt_dir.mkdir(parents=True, exist_ok=True)
    if cfg.threads:
        torch.set_num_threads(int(cfg.threads))
    if len(train_index) == 0 or len(val_index) == 0:
        raise ConfigError(
            f"Trajectron++ needs training and validation samples, got {len(train_index)} and {len(val_index)}"
        )
    torch.manual_seed(cfg.seed)
    model, registrar = build_model(tt, train_index.env, hp, cfg.device)
    opt, sched = make_optimizer(registrar, hp)
    it, epoch, start_batch, seconds, best, wait, stopped = 0, 0, 0, 0.0, math.inf, 0, None
    curve_path = run_dir / "curve.csv"
    if resume:
        last = ckpt_dir / "last.pt"
        if not last.is_file():
            raise ConfigError(f"--resume but {last} does not exist: train into this run folder first")
        st = torch.load(last, map_location=cfg.device, weights_only=False)
        registrar.model_dict.load_state_dict(st["state_dict"])
        opt.load_state_dict(st["optimizer"])
        sched.load_state_dict(st["scheduler"])
        it, epoch, start_batch, seconds = st["iteration"], st["epoch"], st["batch"], st["seconds"]
        best, wait = st["best"], st["wait"]
        torch.set_rng_state(st["torch_rng"])
        for _ in range(it):  # the annealers are functions of their step count
            model.step_annealers(train_index.node_type)
        rows = [r for r in (read_curve(curve_path) if curve_path.is_file() else []) if r["iteration"] <= it]
        _write_curve(curve_path, rows)
        write_val_curve(run_dir / VAL_CURVE, val_points(rows))
        log.info(
            "resumed %s at iteration %d (epoch %d, batch %d, %.0f s trained)", run_dir, it, epoch, start_batch, seconds
        )
        if st.get("stopped"):
            log.info(
                "that run had already stopped (%s); raise --max-iters/--max-minutes or --patience to go on",
                st["stopped"],
            )
    else:
        if cfg.init_from:  # a fine-tuning: the pre-trained weights, a fresh optimiser, count and curve
            start_from(registrar, Path(cfg.init_from), cfg.device)
            log.info("starting from the weights of %s", cfg.init_from)
        _write_curve(curve_path, [])
        write_val_curve(run_dir / VAL_CURVE, [])
    writer = _tensorboard(run_dir / "tb")
    ds = TrajectronDataset(train_index, augment=cfg.augment, seed=cfg.seed)
    running: list[float] = []
    t0 = time.perf_counter() - seconds
    while stopped is None:
        ds.set_epoch(epoch)
        plan = batches(len(ds), cfg.batch_size, cfg.seed, epoch)
        for b in range(start_batch, len(plan)):
            model.set_curr_iter(it)
            model.step_annealers(train_index.node_type)
            opt.zero_grad()
            loss = model.train_loss(tt.collate([ds[int(i)] for i in plan[b]]), train_index.node_type)
            if not torch.isfinite(loss):
                raise TrainingError(f"Trajectron++ training: non-finite loss at iteration {it} (epoch {epoch})")
            loss.backward()
            if hp["grad_clip"] is not None:
                torch.nn.utils.clip_grad_value_(registrar.parameters(), hp["grad_clip"])
            opt.step()
            sched.step()
            it += 1
            running.append(float(loss.item()))
            elapsed = time.perf_counter() - t0
            if cfg.max_iters is not None and it >= cfg.max_iters:
                stopped = "max_iters"
            elif cfg.max_minutes is not None and elapsed >= 60 * cfg.max_minutes:
                stopped = "max_minutes"
            if it % cfg.val_every == 0 or stopped:
                v = validate(model, registrar, val_index, max(cfg.batch_size, 256))
                node_model = model.node_models_dict[train_index.node_type]
                row = {
                    "iteration": it,
                    "epoch": epoch + (b + 1) / len(plan),
                    "seconds": round(elapsed, 2),
                    "train_loss": float(np.mean(running)),
                    **v,
                    "lr": sched.get_last_lr()[0],
                    "kl_weight": float(node_model.kl_weight),
                }
                running = []
                _append_curve(curve_path, row)
                write_val_curve(run_dir / VAL_CURVE, val_points(read_curve(curve_path)))
                if writer is not None:
                    for k, val in row.items():
                        if k != "iteration":
                            writer.add_scalar(f"trajectron/{k}", val, it)
                    writer.add_scalar(CURVE_TAG, v["val_FDE_6s"], round(elapsed))
                    writer.flush()
                improved = v["val_nll"] < best - cfg.min_delta * abs(best) if math.isfinite(best) else True
                if improved:
                    best, wait = v["val_nll"], 0
                    _save(
                        _state(registrar, opt, sched, it, epoch, b + 1, elapsed, best, wait, cfg, hp),
                        ckpt_dir / "best.pt",
                    )
                else:
                    wait += 1
                log.info(
                    "iter %d epoch %.2f: train %.3f val NLL %.3f ADE %.2f FDE6 %.2f (%.0f s)%s",
                    it,
                    row["epoch"],
                    row["train_loss"],
                    v["val_nll"],
                    v["val_ADE"],
                    v["val_FDE_6s"],
                    elapsed,
                    " best" if improved else f" (no improvement {wait}/{cfg.patience})",
                )
                if stopped is None and it >= cfg.min_iters and wait >= cfg.patience:
                    stopped = "plateau"
                nxt = (epoch, b + 1) if b + 1 < len(plan) else (epoch + 1, 0)
                _save(
                    _state(registrar, opt, sched, it, *nxt, elapsed, best, wait, cfg, hp, stopped), ckpt_dir / "last.pt"
                )
                if on_validation is not None:
                    on_validation(it)
            if stopped:
                break
        else:
            epoch, start_batch = epoch + 1, 0
            continue
    if writer is not None:
        writer.close()
    rows = read_curve(curve_path)
    best_row = min(rows, key=lambda r: r["val_nll"])
    return {
        "iterations": it,
        "seconds": round(time.perf_counter() - t0, 1),
        "stopped": stopped,
        "epochs": float(rows[-1]["epoch"]),
        "best_iteration": int(best_row["iteration"]),
        "best_val_nll": float(best_row["val_nll"]),
        "first": rows[0],
        "last": rows[-1],
        "best": best_row,
        "train_samples": len(train_index),
        "val_samples": len(val_index),
        "device": cfg.device,
        "threads": torch.get_num_threads(),
        "fit": asdict(cfg),
        **stop_facts(cfg, it, stopped, rows, best_row, time.perf_counter() - t0),
    }


STOP_REASONS = {"plateau": "plateau", "max_minutes": "time_cap", "max_iters": "max_steps"}  # as metrics.json's


def stop_facts(cfg: FitConfig, iterations: int, stopped: str, rows: list[dict], best_row: dict, seconds: float) -> dict:
    """The `stop/` entries of MTPP's metrics.json (mtpp.fit.stop_facts), for this fit: the best validation is the
    one best.pt holds (lowest val NLL), with its val FDE@6s; `seconds` is the training clock at the end (validations
    included, resumes added up)."""
    import platform

    name = torch.cuda.get_device_name(cfg.device) if str(cfg.device).startswith("cuda") else platform.processor()
    return {
        "stop/reason": STOP_REASONS[stopped],
        "stop/steps": iterations,
        "stop/epochs": round(float(rows[-1]["epoch"]), 3),
        "stop/wall_minutes": round(seconds / 60, 4),  # as val_curve.csv
        "stop/best_step": int(best_row["iteration"]),
        "stop/best_val_FDE_6s": float(best_row["val_FDE_6s"]),
        "stop/validations": len(rows),
        "stop/device": f"1 x {torch.device(cfg.device).type} ({name or 'cpu'}, {torch.get_num_threads()} threads)",
        "stop/val_every_steps": cfg.val_every,
        "stop/patience": cfg.patience,
        "stop/min_delta": cfg.min_delta,
        "stop/min_steps": cfg.min_iters,
        "stop/max_minutes": cfg.max_minutes,
    }


def val_points(rows: list[dict]) -> list[dict]:
    """curve.csv rows as val_curve.csv points (mtpp.callbacks.VAL_CURVE_FIELDS)."""
    return [
        {
            "step": r["iteration"],
            "epoch": r["epoch"],
            "wall_minutes": round(r["seconds"] / 60, 4),
            "val_FDE_6s": r["val_FDE_6s"],
        }
        for r in rows
    ]


def read_curve(path: Path) -> list[dict]:
    """curve.csv as rows of numbers (iteration an int)."""
    with Path(path).open(newline="") as f:
        return [{k: int(v) if k == "iteration" else float(v) for k, v in r.items()} for r in csv.DictReader(f)]


def _write_curve(path: Path, rows: list[dict]) -> None:
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=CURVE_FIELDS)
        w.writeheader()
        w.writerows(rows)


def _append_curve(path: Path, row: dict) -> None:
    with path.open("a", newline="") as f:
        csv.DictWriter(f, fieldnames=CURVE_FIELDS).writerow(
            {k: row[k] if k == "iteration" else f"{row[k]:.6g}" for k in CURVE_FIELDS}
        )


def _tensorboard(folder: Path):
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:  # tensorboard is a core dependency; a stripped environment still gets the CSV
        return None
    return SummaryWriter(str(folder))


def read_checkpoint(path: Path, device: str = "cpu") -> dict:
    """The contents of Trajectron++ checkpoint `path` (best.pt / last.pt of a `train` run); a one-line DataError
    for a file that cannot be read or is not one."""
    from mtpp.errors import DataError

    try:
        st = torch.load(path, map_location=device, weights_only=False)
    except (OSError, RuntimeError, EOFError, pickle.UnpicklingError) as e:
        raise DataError(f"{path}: cannot read the Trajectron++ checkpoint ({e})") from e
    if not isinstance(st, dict) or "state_dict" not in st or "hyperparams" not in st:
        raise DataError(
            f"{path}: not a Trajectron++ checkpoint (no state_dict and hyperparams): give a checkpoints/best.pt or "
            "last.pt of `python -m mtpp.baselines.trajectron train`"
        )
    return st


def _load_weights(registrar, st: dict, path: Path) -> None:
    from mtpp.errors import DataError

    try:
        missing, unexpected = registrar.model_dict.load_state_dict(st["state_dict"], strict=False)
    except RuntimeError as e:  # a tensor of another shape
        raise DataError(f"{path}: checkpoint does not match the model ({str(e).splitlines()[-1].strip()})") from e
    if missing or unexpected:
        raise DataError(
            f"{path}: checkpoint does not match the model (missing {missing[:1]}, unexpected {unexpected[:1]})"
        )


def start_from(registrar, path: Path, device: str = "cpu") -> None:
    """Load the weights of Trajectron++ checkpoint `path` into `registrar`'s model (FitConfig.init_from)."""
    _load_weights(registrar, read_checkpoint(path, device), path)


def load_model(tt, env, path: Path, device: str = "cpu"):
    """A Trajectron over `env` with the parameters of checkpoint `path` (best.pt / last.pt)."""
    st = read_checkpoint(path, device)
    model, registrar = build_model(tt, env, st["hyperparams"], device)
    _load_weights(registrar, st, path)
    registrar.model_dict.eval()
    return model, st


__all__ = ["FitConfig", "fit", "most_likely", "validate", "load_model", "start_from", "batches", "compat"]
