"""Figures for the README and the paper's pictures: lane processing of one sample, and predicted paths.

    python -m mtpp.report.figures --data debug=tiny paths.data_dir=data --auto 2 --ckpt last.ckpt --out docs/img
    mtpp-plot --cache data/cache/<key> --samples 12 scene-0061/<instance>/17 --predictions predictions.npz

Works on any source: the sample comes from the processed cache, the surrounding lanes from the source scene
(re-read through the cache's source config), and the lane selection is recomputed with the cache's own
processing config (the same `LaneIndex.select` the pre-processing ran).
"""

from __future__ import annotations

import argparse
import logging
from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from mtpp.checkpoints import check_trained_processing  # noqa: E402
from mtpp.data.cache import SampleCache  # noqa: E402
from mtpp.data.lane_geometry import cos_limit, direction_ok, point_dist2, virtual_point  # noqa: E402
from mtpp.data.lane_index import LaneIndex  # noqa: E402
from mtpp.data.samples import ProcessConfig, frame_to_world, sample_inputs, track_series  # noqa: E402
from mtpp.errors import DataError  # noqa: E402
from mtpp.predictions import Pred, baseline_predictions, by_row, load_predictions, predictions_of  # noqa: E402

log = logging.getLogger("mtpp.figures")

SIDE_COLOURS = ("tab:green", "tab:red", "tab:orange")  # left, middle, right (paper: middle red, right orange)
SIDE_NAMES = ("left", "middle", "right")
PATH_COLOURS = ("tab:purple", "tab:cyan", "tab:brown")
DPI = 90


# ---- loading ----
def open_cache(cache: str | Path | None = None, overrides: list[str] | None = None) -> SampleCache:
    """A processed cache: a folder, or the one the train config with `overrides` uses (built if missing)."""
    if cache is not None:
        return SampleCache(Path(cache))
    from hydra import compose, initialize_config_dir
    from hydra.utils import instantiate

    from mtpp.cli import CONF_DIR

    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        cfg = compose("train", overrides=list(overrides or []))
    dm = instantiate(cfg.data)
    dm.prepare_data()
    return SampleCache(dm.cache_folder)


def resolve_sample(cache: SampleCache, spec: str | int) -> int:
    """Cache row of a sample given as a row number or as 'scene/instance/keyframe'."""
    if isinstance(spec, int) or str(spec).isdigit():
        row = int(spec)
        if not 0 <= row < len(cache):
            raise DataError(f"sample row {row} out of range: the cache has {len(cache)} samples")
        return row
    try:
        scene, inst, kf = str(spec).rsplit("/", 2)
        key = (scene, inst, int(kf))
    except ValueError:
        raise DataError(f"sample {spec!r}: give a row number or scene/instance/keyframe") from None
    for row in range(len(cache)):
        if cache.sample_id(row) == key:
            return row
    raise DataError(f"sample {spec!r} is not in the cache {cache.folder}")


def pick_samples(cache: SampleCache, n: int, rows: np.ndarray | None = None) -> list[int]:
    """n illustrative rows: all three lanes present, turning first, spread over the cache."""
    a = cache.arrays
    rows = np.arange(len(cache)) if rows is None else np.asarray(rows)
    full = rows[np.asarray(a["lane_mask"])[rows].all(1)]
    pool = full if len(full) >= n else rows
    turning = pool[np.asarray(a["turn"])[pool]]
    picks = list(turning[np.linspace(0, len(turning) - 1, min(n, len(turning))).astype(int)]) if len(turning) else []
    rest = [r for r in pool[np.linspace(0, len(pool) - 1, n).astype(int)] if r not in picks]
    return [int(r) for r in (picks + rest)[:n]]


def load_scene(cache: SampleCache, name: str):
    """The source Scene `name`, re-read through the cache's source config."""
    import inspect

    from hydra.utils import get_class, instantiate

    src = dict(cache.meta["source"])
    takes_filter = "scenes" in inspect.signature(get_class(src["_target_"])).parameters
    source = instantiate({**src, "scenes": [name]} if takes_filter else src)  # ScenarioNet has no scene filter
    for scene in source.scenes():
        if scene.name == name:
            return scene
    raise DataError(f"scene {name!r} not found in the source {src.get('_target_')}")


# ---- the lane-processing steps of one sample ----
@dataclass
class LaneSteps:
    """Everything the lane-processing picture shows, in world coordinates."""

    position: np.ndarray  # (2,) p_t
    history: np.ndarray  # (H+1, 2) input past positions (causal, as the sample's), oldest first
    direction: np.ndarray  # (2,) X_t = p_t - p_{t-1}, or the heading of a stopped agent (agent_direction)
    lanes: dict[str, np.ndarray]  # every usable lane, resampled (id -> (M, 2))
    kept: list[str]  # lanes within the radius that pass the direction filter
    removed: list[str]  # lanes within the radius in the wrong direction
    selection: object  # LaneSelection (left, middle, right)
    middle_dir: np.ndarray  # (2,) L_a of the middle lane at its nearest point
    virtual: list[tuple[int, np.ndarray]]  # (input 0/1/2, virtual point) per extension step
    radius: float


def lane_steps(scene, cache: SampleCache, row: int) -> LaneSteps:
    """Recompute the lane selection of cache row `row` on its scene, keeping the intermediate steps."""
    p = ProcessConfig(**cache.meta["process"])
    _, inst, t = cache.sample_id(row)
    track = scene.tracks[inst]
    _, xy, _ = track_series(track, scene.dt, p)
    index = LaneIndex(scene.lanes.centerlines, scene.lanes.successors, spacing=p.spacing, polygons=scene.lanes.polygons)
    s, reason = sample_inputs(xy[: t + 1], track.heading[: t + 1], index, p, scene.dt)  # the sample's own inputs
    if s is None:
        raise DataError(f"row {row}: the lane selection now drops the sample ({reason})")
    pos, d, sel = s.position, s.direction, s.selection
    if np.hypot(*(pos - np.asarray(cache.arrays["origin"][row]))) > 1e-3:
        log.warning("row %d: recomputed position differs from the cache (source changed?)", row)
    kept, removed, cmin = [], [], cos_limit(p.max_angle_deg)
    mid_dir = np.zeros(2)
    for lane_id, line in index.resampled.items():
        d2 = point_dist2(line[:, 0], line[:, 1], pos[0], pos[1])
        a = int(np.argmin(d2))
        if d2[a] > p.lane_radius**2:
            continue
        L = line[max(a, 1)] - line[max(a, 1) - 1]  # L_1 := L_2
        (kept if direction_ok(d[0], d[1], L[0], L[1], cmin) else removed).append(lane_id)
        if lane_id == sel.lane_ids[1][0]:
            mid_dir = L
    virtual = []
    for k, ids in enumerate(sel.lane_ids):
        for lane_id in (ids or ())[:-1]:
            last = index.resampled[lane_id]
            L = last[-1] - last[-2]
            vx, vy, _ = virtual_point(last[-1, 0], last[-1, 1], L[0], L[1], p.spacing)
            virtual.append((k, np.array([vx, vy])))
    return LaneSteps(pos, s.history, d, index.resampled, kept, removed, sel, mid_dir, virtual, p.lane_radius)


def _lanes_grey(ax, lanes: dict[str, np.ndarray], **kw) -> None:
    for line in lanes.values():
        ax.plot(line[:, 0], line[:, 1], color="0.8", lw=0.8, zorder=1, **kw)


def _agent(ax, history: np.ndarray, direction: np.ndarray | None = None) -> None:
    ax.plot(history[:, 0], history[:, 1], "o-", color="tab:blue", ms=3, lw=1.5, zorder=5, label="history")
    if direction is not None and np.hypot(*direction) > 1e-6:
        u = 8.0 * direction / np.hypot(*direction)
        ax.annotate(
            "", history[-1] + u, history[-1], arrowprops=dict(arrowstyle="->", color="tab:blue", lw=1.5), zorder=6
        )


def _window(ax, pts: np.ndarray, pad: float = 10.0) -> None:
    lo, hi = pts.min(0) - pad, pts.max(0) + pad
    c, half = (lo + hi) / 2, (hi - lo).max() / 2
    ax.set_xlim(c[0] - half, c[0] + half)
    ax.set_ylim(c[1] - half, c[1] + half)
    ax.set_aspect("equal")
    ax.tick_params(labelsize=7)


def plot_lane_processing(steps: LaneSteps, path: str | Path, title: str = "", dpi: int = DPI) -> Path:
    """Two panels: (1) surrounding lanes and the direction filter; (2) dividing line, the three selected lanes
    from their nearest point l_a on, and the extension's virtual points."""
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 5))
    s = steps
    _lanes_grey(a1, s.lanes)
    for ids, colour, label in ((s.kept, "tab:blue", "same direction"), (s.removed, "gold", "wrong direction")):
        for i, lane_id in enumerate(ids):
            line = s.lanes[lane_id]
            a1.plot(line[:, 0], line[:, 1], color=colour, lw=2, alpha=0.6, zorder=2, label=label if i == 0 else None)
    a1.add_patch(plt.Circle(s.position, s.radius, fill=False, ls="--", color="0.5", lw=0.8))
    _agent(a1, s.history, s.direction)
    a1.set_title("1. direction filtering", fontsize=9)
    _window(a1, np.array([s.position - s.radius, s.position + s.radius]), pad=5)
    a1.legend(fontsize=7, loc="lower left")

    sel = s.selection
    pts = np.concatenate([sel.points[k] for k in range(3) if sel.mask[k]] + [s.history])
    _window(a2, pts)
    x0, x1, y0, y1 = *a2.get_xlim(), *a2.get_ylim()
    _lanes_grey(a2, s.lanes)
    m, u = sel.nearest[1], s.middle_dir / max(np.hypot(*s.middle_dir), 1e-9)
    n, far = np.array([-u[1], u[0]]), 4 * max(x1 - x0, y1 - y0)  # left normal
    line = np.array([m - far * u, m + far * u])
    for sign, colour, label in ((1, "tab:green", "left region"), (-1, "tab:orange", "right region")):
        a2.fill(
            *np.array([line[0], line[1], line[1] + sign * far * n, line[0] + sign * far * n]).T,
            color=colour,
            alpha=0.07,
            zorder=0,
            label=label,
        )
    a2.plot(*line.T, "k--", lw=0.8, zorder=2, label="dividing line")
    for k in range(3):
        if sel.mask[k]:
            p = sel.points[k]
            chunks = f" ({len(sel.lane_ids[k])} chunks)" if len(sel.lane_ids[k]) > 1 else ""
            a2.plot(
                p[:, 0],
                p[:, 1],
                ".-",
                color=SIDE_COLOURS[k],
                lw=2,
                ms=4,
                zorder=3,
                label=f"{SIDE_NAMES[k]} lane{chunks}",
            )
            a2.plot(*sel.nearest[k], "s", color=SIDE_COLOURS[k], ms=6, mec="k", zorder=4)
        else:
            a2.plot([], [], color=SIDE_COLOURS[k], label=f"{SIDE_NAMES[k]} lane: padded (mask F)")
    for i, (k, v) in enumerate(s.virtual):
        a2.plot(*v, "*", color=SIDE_COLOURS[k], ms=12, mec="k", zorder=6, label="virtual point" if i == 0 else None)
    _agent(a2, s.history, s.direction)
    a2.set_xlim(x0, x1)
    a2.set_ylim(y0, y1)
    a2.set_title("2. three lanes (squares: l_a), extension (stars)", fontsize=9)
    a2.legend(fontsize=6, loc="lower left")
    if title:
        fig.suptitle(title, fontsize=9)
    return save_figure(fig, path, dpi)


def save_figure(fig, path: str | Path, dpi: int) -> Path:
    """Write `fig` to `path` (its folder made), tight, and close it."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path


# ---- predictions: {cache row: (world paths (K, T, 2), probs (K,))}, through mtpp.predictions ----
def _batch(cache: SampleCache, rows: list[int]):
    from mtpp.data.batch import Batch
    from mtpp.data.dataset import SampleDataset

    ds = SampleDataset(cache, np.asarray(rows))
    return Batch.collate([ds[i] for i in range(len(ds))])


def checkpoint_predictions(ckpt: str | Path, cache: SampleCache, rows: list[int]) -> dict[int, Pred]:
    """MTPP paths of `rows` from a checkpoint (CPU); refused when the cache is processed in a way that changes
    the model's inputs."""
    import torch

    from mtpp.checkpoints import load_module

    model = load_module(ckpt, key=None).eval()
    check_trained_processing(model.hparams, cache.meta["process"], str(ckpt))
    with torch.no_grad():
        out = model(_batch(cache, rows))
    pred = predictions_of(cache, rows, out.paths.double().numpy(), out.probs.double().numpy(), frame=True)
    return by_row(pred, cache, rows, str(ckpt))


def file_predictions(npz: str | Path, cache: SampleCache, rows: list[int]) -> dict[int, Pred]:
    """The rows of an eval.py predictions.npz (world paths, checked) that match `rows` by sample key."""
    return by_row(load_predictions(npz), cache, rows, str(npz))


def plot_predictions(
    cache: SampleCache,
    row: int,
    methods: dict[str, Pred],
    path: str | Path,
    scene=None,
    title: str = "",
    dpi: int = DPI,
) -> Path:
    """One panel per method: history, ground truth, its paths labelled with their probabilities."""
    a = cache.arrays
    origin, rot = np.asarray(a["origin"][row]), float(a["rotation"][row])
    hist, fut = frame_to_world(a["history"][row], origin, rot), frame_to_world(a["future"][row], origin, rot)
    lanes, mask = frame_to_world(a["lanes"][row], origin, rot), np.asarray(a["lane_mask"][row])
    fig, axes = plt.subplots(1, len(methods), figsize=(4.6 * len(methods), 4.6), squeeze=False)
    pts = np.concatenate([hist, fut] + [p.reshape(-1, 2) for p, _ in methods.values()])
    for ax, (name, (paths, probs)) in zip(axes[0], methods.items()):
        _window(ax, pts, pad=8)
        if scene is not None:
            _lanes_grey(ax, {k: v for k, v in scene.lanes.centerlines.items()})
        for k in range(3):
            if mask[k]:
                ax.plot(lanes[k, :, 0], lanes[k, :, 1], color=SIDE_COLOURS[k], lw=4, alpha=0.15, zorder=1)
        _agent(ax, hist)
        ax.plot(fut[:, 0], fut[:, 1], "o-", color="k", ms=2.5, lw=1.2, zorder=4, label="ground truth")
        for rank, k in enumerate(np.argsort(-probs)[:3]):
            c = PATH_COLOURS[rank]
            ax.plot(
                paths[k, :, 0],
                paths[k, :, 1],
                "o--",
                color=c,
                ms=2.5,
                lw=1.2,
                zorder=3,
                label=f"path {rank + 1}: p={probs[k]:.2f}",
            )
        err = np.hypot(*(paths[np.argmax(probs), -1] - fut[-1]))
        ax.set_title(f"{name}   (FDE 6s of top path: {err:.1f} m)", fontsize=9)
        ax.legend(fontsize=7, loc="lower left")
    if title:
        fig.suptitle(title, fontsize=9)
    return save_figure(fig, path, dpi)


def sample_title(cache: SampleCache, row: int) -> str:
    scene, inst, kf = cache.sample_id(row)
    return f"{scene}, agent {inst[:8]}, keyframe {kf} (row {row})"


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(
        prog="mtpp-plot",
        description=__doc__.split("\n")[0],
        epilog=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    g = p.add_mutually_exclusive_group()
    g.add_argument("--cache", type=Path, help="a processed cache folder (data/cache/<key>)")
    g.add_argument(
        "--data",
        nargs="*",
        default=[],
        metavar="OVERRIDE",
        help="Hydra overrides of conf/train.yaml selecting the data (e.g. debug=tiny paths.data_dir=data)",
    )
    p.add_argument("--samples", nargs="*", default=[], help="row numbers or scene/instance/keyframe")
    p.add_argument("--auto", type=int, default=0, help="also pick this many illustrative samples")
    p.add_argument("--ckpt", type=Path, help="an MTPP checkpoint for the prediction figure")
    p.add_argument("--predictions", type=Path, help="an eval.py predictions.npz for the prediction figure")
    p.add_argument("--label", default="MTPP", help="title of the model panel (say which model made it)")
    p.add_argument(
        "--baseline", default="cv", help="physics baseline shown beside it (cv | ca | ctrv | kalman | lane_cv)"
    )
    p.add_argument("--kind", nargs="+", choices=("lanes", "predictions"), default=["lanes", "predictions"])
    p.add_argument("--out", type=Path, default=Path("figures"))
    p.add_argument("--dpi", type=int, default=DPI)
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    cache = open_cache(args.cache, args.data)
    rows = [resolve_sample(cache, s) for s in args.samples]
    rows += [r for r in pick_samples(cache, args.auto) if r not in rows] if args.auto else []
    if not rows:
        p.error("no samples: give --samples and/or --auto N")
    preds: dict[int, Pred] = {}
    if args.predictions:
        preds = file_predictions(args.predictions, cache, rows)
    elif args.ckpt:
        preds = checkpoint_predictions(args.ckpt, cache, rows)
    base = by_row(baseline_predictions(args.baseline, cache, rows), cache, rows) if "predictions" in args.kind else {}
    for row in rows:
        scene = load_scene(cache, cache.sample_id(row)[0])
        if "lanes" in args.kind:
            print(
                plot_lane_processing(
                    lane_steps(scene, cache, row), args.out / f"lanes_{row}.png", sample_title(cache, row), args.dpi
                )
            )
        if "predictions" in args.kind:
            methods = ({args.label: preds[row]} if row in preds else {}) | {args.baseline.upper(): base[row]}
            print(
                plot_predictions(
                    cache, row, methods, args.out / f"predictions_{row}.png", scene, sample_title(cache, row), args.dpi
                )
            )


if __name__ == "__main__":
    main()
