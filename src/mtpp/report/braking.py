"""Can the real training scenes teach CV to brake? A check of issue 30's idea for fast cars, needing no network.

    python -m mtpp.report.braking --dataroot ../shared/data/nuscenes-mini-scenarionet

Real fast cars end behind CV at 6 s (`python -m mtpp.report.speed`), and the recipe's nested choice gives them CV
itself. This check fits the simplest correction that could carry over: per speed band (the recipe's, from 8 m/s)
and future step, a braking factor f >= 0 on the CV path, position = (1 - f) CV, by the recipe's own fit
(`mtpp.models.residual.least_squares_factors` with the offsets -CV: least squares on the training scenes, shrunk
by the multiplier its nested leave-one-training-scene-out picks). It is fitted leave-one-scene-out over the
folder's scenes, as `mtpp.crossval` folds are, on the recipe's samples of every scene, and each held-out scene
is predicted with the factors of the others. It prints FDE@6s per band of CV, LANE_CV, the braking CV without
the nested shrink (f as fitted) and with it, and each fold's fitted factor at 6 s.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

SHRINK = (0.0, 0.25, 0.5, 0.75, 1.0)  # the recipe's multipliers (conf/experiment/real.yaml)


def real_samples(dataroot: str) -> dict[str, np.ndarray]:
    """The recipe's samples of every scene of `dataroot` (all in one split): features (N, H, F), future (N, T, 2),
    lanes (N, 3, P, 2), lane_mask (N, 3), scene (N,) int (index into `names`), names (S,)."""
    from mtpp.crossval import recipe_data

    dm = recipe_data(dataroot, ["data.split.ratios=[0,0,1]"], "test")
    keys = ("features", "future", "lanes", "lane_mask", "index")
    parts = {k: [] for k in keys}
    for b in dm.test_dataloader():
        for k in keys:
            parts[k].append(getattr(b, k).numpy())
    out = {k: np.concatenate(v) for k, v in parts.items()}
    scene_of_row = np.asarray(dm.cache.arrays["scene"])[np.asarray(dm.rows["test"])]
    out["scene"] = scene_of_row[out.pop("index")]
    out["names"] = np.asarray(dm.cache.meta["scenes"])
    return out


def braking_paths(
    cv: torch.Tensor, future: torch.Tensor, band: torch.Tensor, bands: int, scene: torch.Tensor, shrink: bool
) -> tuple[torch.Tensor, dict[int, torch.Tensor]]:
    """((N, T, 2) each sample's (1 - f) CV with f fitted on the other scenes' samples of its band, {held-out scene:
    (bands, T) its f}); cv and future (N, T, 2) in the frame, band and scene (N,) long. shrink: with the nested
    multipliers (each training scene left out in turn), else f as fitted."""
    from mtpp.models.residual import least_squares_factors

    out, factors = cv.clone(), {}
    for s in torch.unique(scene).tolist():
        held = scene == s
        train = ~held
        f = least_squares_factors(
            -cv[train],
            future[train] - cv[train],
            band[train],
            bands,
            scene[train] if shrink else None,
            SHRINK if shrink else None,
        )  # (bands, T)
        out[held] = (1.0 - f[band[held]])[..., None] * cv[held]
        factors[int(s)] = f
    return out, factors


def report(samples: dict[str, np.ndarray], edges: tuple[float, ...] = (8.0,)) -> str:
    """Markdown: FDE@6s per speed band (and all) of CV, LANE_CV and the braking CV (as fitted, and shrunk), then
    each fold's factor at 6 s per band."""
    from mtpp.baselines.lane_following import lane_following
    from mtpp.baselines.physics import constant_velocity
    from mtpp.models.residual import CVResidual, OffsetScale

    feats = torch.as_tensor(samples["features"], dtype=torch.float64)
    future = torch.as_tensor(samples["future"], dtype=torch.float64)
    scene = torch.as_tensor(samples["scene"], dtype=torch.long)
    steps = future.shape[1]
    history = feats[..., :2].numpy()
    cv = torch.from_numpy(constant_velocity(history, steps) - history[:, -1:, :])  # (N, T, 2) in the frame
    lane = torch.from_numpy(
        lane_following(history, samples["lanes"].astype(np.float64), samples["lane_mask"]) - history[:, -1:, :]
    )
    speed = CVResidual.speed(feats)
    band = OffsetScale(steps, edges).band(speed)
    bands = len(edges) + 1
    fitted, _ = braking_paths(cv, future, band, bands, scene, shrink=False)
    shrunk, factors = braking_paths(cv, future, band, bands, scene, shrink=True)
    methods = {"CV": cv, "LANE_CV": lane, "braking CV (as fitted)": fitted, "braking CV (nested shrink)": shrunk}
    fde = {m: (p[:, -1] - future[:, -1]).norm(dim=-1) for m, p in methods.items()}  # (N,) each
    bounds = [0.0, *edges, float("inf")]
    labels = [f"{lo:g}-{hi:g}" if hi < float("inf") else f">= {lo:g}" for lo, hi in zip(bounds, bounds[1:])]
    lines = ["| speed (m/s) | samples | scenes | " + " | ".join(f"FDE@6s {m}" for m in methods) + " |"]
    lines.append("|---|---:|---:|" + "---:|" * len(methods))
    for k, label in [*enumerate(labels), (None, "all")]:
        keep = band == k if k is not None else torch.ones_like(band, dtype=torch.bool)
        if keep.any():
            cells = " | ".join(f"{float(e[keep].mean()):.2f}" for e in fde.values())
            lines.append(f"| {label} | {int(keep.sum())} | {len(torch.unique(scene[keep]))} | {cells} |")
    names = samples["names"]
    lines += ["", "Each fold's braking factor f at 6 s (nested shrink; 0: CV), per band:", ""]
    lines += ["| held-out scene | " + " | ".join(labels) + " |", "|---|" + "---:|" * bands]
    for s, f in sorted(factors.items()):
        counts = [int(((band == k) & (scene == s)).sum()) for k in range(bands)]
        cells = " | ".join(f"{float(f[k, -1]):.2f} ({n} held out)" for k, n in enumerate(counts))
        lines.append(f"| {names[s]} | {cells} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dataroot", required=True, help="a folder of ScenarioNet scenes (data=scenarionet)")
    args = parser.parse_args(argv)
    print(report(real_samples(args.dataroot)))


if __name__ == "__main__":
    main()
