"""`python eval.py ckpt_path=... data=...`: score a checkpoint or a physics baseline, write metrics.json."""
from __future__ import annotations

import logging
from pathlib import Path

import hydra
import lightning as L
import numpy as np
import torch
from hydra.utils import instantiate
from omegaconf import DictConfig

from mtpp.cli import CONF_DIR, metric_table, provenance, run_guarded, write_json_atomic
from mtpp.data.samples import frame_to_world
from mtpp.errors import ConfigError

log = logging.getLogger("mtpp.eval")


def save_predictions(path: Path, dm, index: np.ndarray, paths: np.ndarray, probs: np.ndarray) -> None:
    ids = [dm.cache.sample_id(int(i)) for i in index]
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp.npz")
    np.savez(tmp, scene=np.array([i[0] for i in ids]), instance=np.array([i[1] for i in ids]),
             keyframe=np.array([i[2] for i in ids]), paths=paths, probs=probs)
    tmp.replace(path)


def evaluate(cfg: DictConfig) -> dict[str, float]:
    out_dir = Path(cfg.paths.output_dir)
    L.seed_everything(cfg.seed, workers=True)
    dm = instantiate(cfg.data)
    dm.prepare_data()
    dm.setup("test")
    loader = dm.eval_dataloader(cfg.split)
    prefix = f"{cfg.split}/"
    if cfg.get("baseline"):
        from mtpp.baselines.evaluate import baseline_paths, evaluate_baseline

        metrics = evaluate_baseline(cfg.baseline, loader, prefix="test/")
        name = cfg.baseline.upper()
        batches = [(b, baseline_paths(cfg.baseline, b)) for b in loader] if cfg.save_predictions else []
        pred = [(b.index, frame_to_world(p.numpy(), b.origin.numpy(), b.rotation.numpy()), torch.ones(p.shape[:2]).numpy()) for b, p in batches]
    else:
        if not cfg.get("ckpt_path"):
            raise ConfigError("eval needs ckpt_path=<checkpoint> or baseline=cv|ca|ctrv|kalman")
        from mtpp.models.module import MTPPModule

        if not Path(cfg.ckpt_path).exists():
            raise ConfigError(f"checkpoint not found: {cfg.ckpt_path}")
        model = MTPPModule.load_from_checkpoint(cfg.ckpt_path, map_location="cpu")
        trainer = instantiate(cfg.trainer, default_root_dir=str(out_dir))
        metrics = {k: float(v) for k, v in trainer.test(model, dataloaders=loader)[0].items()}
        name = "MTPP"
        pred = []
        if cfg.save_predictions:
            for out in trainer.predict(model, dataloaders=loader):
                b_index = out["index"].cpu()
                rows = dm.cache.arrays
                origin, rotation = rows["origin"][b_index.numpy()], rows["rotation"][b_index.numpy()]
                pred.append((b_index, frame_to_world(out["paths"].cpu().numpy(), origin, rotation), out["probs"].cpu().numpy()))
    if prefix != "test/":
        metrics = {prefix + k.split("/", 1)[1]: v for k, v in metrics.items()}
    if pred:
        save_predictions(out_dir / "predictions.npz", dm, torch.cat([p[0] for p in pred]).numpy(),
                         np.concatenate([p[1] for p in pred]), np.concatenate([p[2] for p in pred]))
    write_json_atomic(out_dir / "metrics.json", {**metrics, "choice/method": name, "choice/split": cfg.split,
                                                   **dm.evaluation_choices, **provenance(),
                                                   **{f"data/{k}": v for k, v in dm.report.items()}})
    print(metric_table({name: metrics}, prefix=prefix))
    return metrics


@hydra.main(version_base="1.3", config_path=CONF_DIR, config_name="eval")
def main(cfg: DictConfig) -> None:
    run_guarded(evaluate, cfg)


if __name__ == "__main__":
    main()
