"""A cross-validated method's errors by the agents' current speed, beside CV on the same samples.

    python -m mtpp.report.speed outputs/results/crossval/recipe      # one folder per test scene (mtpp.crossval)

For each fold it loads the tested checkpoint (`ckpt/tested` of the fold's metrics.json) and the run's own data
config, predicts its test samples and pools, per band of the speed of the input's last step: FDE@6s of the most
probable path and of CV, and how far ahead of CV along the direction of motion each ends at 6 s (negative:
behind, i.e. braking), with the truth's for reference. The pooled "all" row equals the fold runs' pooled test
metrics. Then, for a method with offsets' factors (model.offset_scale), each fold's factors per speed band at
1-6 s. The README's cross-validation reading (which speeds MTPP gains or loses on) comes from it.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from mtpp.errors import ConfigError

BANDS = (0.0, 1.0, 4.0, 8.0, 11.0, 14.0)  # m/s, lower edges; the last band is open


def fold_rows(run: Path) -> np.ndarray:
    """(N, 5) per test sample of one fold run: speed (m/s), FDE@6s of MTPP and of CV, and how far MTPP and the
    truth end ahead of CV at 6 s along the input's last step (m; negative: behind)."""
    from hydra.utils import instantiate
    from omegaconf import OmegaConf

    from mtpp.baselines.evaluate import baseline_paths
    from mtpp.eval import load_module

    metrics = json.loads((run / "metrics.json").read_text())
    ckpt = metrics.get("ckpt/tested")
    if ckpt in (None, "final"):  # older runs tested their final weights without saving them
        raise ConfigError(f"{run}: metrics.json names no tested checkpoint file (ckpt/tested={ckpt}); rerun the fold")
    cfg = OmegaConf.load(run / ".hydra" / "config.yaml")
    dm = instantiate(cfg.data)
    dm.prepare_data()
    dm.setup("test")
    model = load_module(ckpt, dm).eval()  # one-line errors for a missing or unfitting checkpoint
    head = model.net.residual  # the model's own reading of the speed
    rows = []
    with torch.no_grad():
        for b in dm.test_dataloader():
            out = model(b)
            top = out.paths[torch.arange(len(b)), out.probs.argmax(-1)]  # (B, T, 2)
            cv = baseline_paths("cv", b)[:, 0]  # (B, T, 2)
            step = head.last_step(b.features)  # (B, 2) the input's last step, as the model's bands read it
            unit = step / step.norm(dim=-1, keepdim=True).clamp(min=1e-6)
            rows.append(
                torch.stack(
                    [
                        head.speed(b.features),
                        (top[:, -1] - b.future[:, -1]).norm(dim=-1),
                        (cv[:, -1] - b.future[:, -1]).norm(dim=-1),
                        ((top[:, -1] - cv[:, -1]) * unit).sum(-1),
                        ((b.future[:, -1] - cv[:, -1]) * unit).sum(-1),
                    ],
                    1,
                )
            )
    return torch.cat(rows).double().numpy()


def speed_table(rows: np.ndarray, bands: tuple[float, ...] = BANDS) -> str:
    """Markdown: one line per speed band (and all samples) of the pooled rows of `fold_rows`."""
    lines = [
        "| speed (m/s) | samples | FDE@6s MTPP | FDE@6s CV | MTPP ahead of CV at 6 s (m) | truth ahead of CV (m) |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    edges = list(bands) + [np.inf]
    for (lo, hi), label in [
        ((a, b), f"{a:g}-{b:g}" if b < np.inf else f">= {a:g}") for a, b in zip(edges, edges[1:])
    ] + [((-np.inf, np.inf), "all")]:
        k = (rows[:, 0] >= lo) & (rows[:, 0] < hi)
        if k.any():
            r = rows[k].mean(0)
            lines.append(f"| {label} | {int(k.sum())} | {r[1]:.2f} | {r[2]:.2f} | {r[3]:+.2f} | {r[4]:+.2f} |")
    return "\n".join(lines)


def fold_factors(run: Path) -> tuple[list[float], np.ndarray] | None:
    """(speed edges in m/s, (bands, T) factors) of the offsets in a fold run's tested checkpoint; None without."""
    from mtpp.models.residual import saved_factors

    metrics = json.loads((run / "metrics.json").read_text())
    saved = saved_factors(torch.load(metrics["ckpt/tested"], map_location="cpu", weights_only=False))
    return None if saved is None else (saved[0], saved[1].double().numpy())


def fold_targets(run: Path) -> list[str] | None:
    """Per speed band, what a fold's factors shrink toward ("CV" or "LANE_CV", model.lane_prior's choice saved in
    its tested checkpoint); None for a model without lane_prior."""
    from mtpp.models.residual import LANE_WEIGHT

    metrics = json.loads((run / "metrics.json").read_text())
    state = torch.load(metrics["ckpt/tested"], map_location="cpu", weights_only=False)["state_dict"]
    weight = state.get("net." + LANE_WEIGHT)
    return None if weight is None else ["LANE_CV" if float(w) > 0 else "CV" for w in weight]


def factor_table(
    folds: dict[str, tuple[list[float], np.ndarray]],
    steps_per_s: int = 2,
    targets: dict[str, list[str]] | None = None,
) -> str:
    """Markdown: per fold (its test scene) and speed band, the factors on the offsets at 1-6 s (0: CV itself, or
    with `targets` the band's target, CV or LANE_CV, in a column of its own)."""
    steps = min(f.shape[1] for _e, f in folds.values())
    secs = [h for h in range(1, 7) if steps_per_s * h <= steps]  # the whole seconds the factors reach
    t = [steps_per_s * h - 1 for h in secs]  # their step indices
    col = "target | " if targets else ""
    lines = [f"| fold (test scene) | speed band (m/s) | {col}" + " | ".join(f"{h} s" for h in secs) + " |"]
    lines.append("|---|---|" + ("---|" if targets else "") + "---:|" * len(t))
    for scene, (edges, factor) in sorted(folds.items()):
        bounds = [0.0, *edges, np.inf]
        for k, row in enumerate(factor):
            lo, hi = bounds[k], bounds[k + 1]
            band = f"{lo:g}-{hi:g}" if hi < np.inf else f">= {lo:g}"
            target = f"{(targets.get(scene) or ['CV'] * len(factor))[k]} | " if targets else ""
            lines.append(f"| {scene} | {band} | {target}" + " | ".join(f"{row[i]:.2f}" for i in t) + " |")
    return "\n".join(lines)


def report(runs: list[Path]) -> str:
    """Markdown: the speed table of the fold runs pooled, then (for a method with factors) their factor table."""
    text = speed_table(np.concatenate([fold_rows(run) for run in runs]))
    factors = {run.name: f for run in runs if (f := fold_factors(run)) is not None}
    targets = {run.name: g for run in runs if (g := fold_targets(run)) is not None}
    if factors:
        zero = "the band's target (CV or LANE_CV)" if targets else "CV itself"
        text += (
            f"\n\nThe offsets' factors of each fold's tested checkpoint (0: {zero}, 1: the network's offsets):"
            f"\n\n{factor_table(factors, targets=targets or None)}"
        )
    return text


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(prog="python -m mtpp.report.speed", description=__doc__.split("\n")[0])
    p.add_argument("method_dir", type=Path, help="a method's folder of fold runs (<crossval --out>/<method>)")
    args = p.parse_args(argv)
    runs = sorted(d for d in args.method_dir.iterdir() if (d / "metrics.json").is_file())
    if not runs:
        raise SystemExit(f"mtpp: error: {args.method_dir}: no fold runs (folders with a metrics.json)")
    print(report(runs))


if __name__ == "__main__":
    main()
