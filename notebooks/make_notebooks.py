"""Write the two tutorial notebooks (outputs stripped): `python notebooks/make_notebooks.py`.

The notebooks are generated from this file so that they stay reviewable as plain Python; edit here, rerun.
"""

from __future__ import annotations

from pathlib import Path

import nbformat
from nbformat.v4 import new_code_cell, new_markdown_cell, new_notebook

HERE = Path(__file__).resolve().parent

SETUP = '''\
# Parameters (environment variables, so that tests can run this notebook tiny):
#   MTPP_NB_DATA_DIR  where worlds and caches go (default: <repo>/data)
#   MTPP_NB_TINY=1    a 6-scene world and a 3-batch training run (seconds) instead of the default world
import os
from pathlib import Path

import numpy as np
import matplotlib.pyplot as plt
from IPython.display import Image, display
from hydra import compose, initialize_config_dir
from hydra.utils import instantiate

from mtpp.cli import CONF_DIR

REPO = Path(CONF_DIR).parent
DATA_DIR = Path(os.environ.get("MTPP_NB_DATA_DIR", REPO / "data")).resolve()
TINY = os.environ.get("MTPP_NB_TINY", "0") == "1"
FIG_DIR = DATA_DIR / "notebook_figures"
OVERRIDES = [f"paths.data_dir={DATA_DIR}", "logger=csv"] + (["debug=tiny"] if TINY else [])


def config(*extra):
    """The training config, composed exactly as `python train.py ...` would."""
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        return compose("train", overrides=OVERRIDES + list(extra))


cfg = config()
print("data dir:", DATA_DIR, "| tiny:", TINY)'''

NB1 = [
    new_markdown_cell("""\
# 01 — Data and lane processing

This notebook walks through the data side of `mtpp`:

1. a **source** (here the synthetic world, written in the real nuScenes format and read with the devkit)
   yields `mtpp.domain.Scene` objects: tracks on a 2 Hz keyframe timeline plus a lane graph;
2. the paper's **lane processing** turns each vehicle at each keyframe into a sample with three candidate
   lanes (direction filter, nearest three lanes, lane extension);
3. the processed samples are **cached** once and served as typed `Batch`es.

Swap the data source with the same overrides as `train.py`, e.g. `data=nuscenes data.dataroot=/path`."""),
    new_code_cell(SETUP),
    new_markdown_cell(
        "## 1. Source → Scene\nThe source config is `cfg.data.source`; instantiating it generates the "
        "synthetic world on first use."
    ),
    new_code_cell("""\
source = instantiate(cfg.data.source)
scene = next(iter(source.scenes()))
vehicles = [t for t in scene.tracks.values() if t.is_vehicle]
print(f"{len(source)} scenes; first: {scene.name} on {scene.map_name}, {scene.num_steps} keyframes "
      f"({scene.dt} s apart), {len(vehicles)} vehicles, {len(scene.lanes)} lane centrelines")"""),
    new_code_cell("""\
fig, ax = plt.subplots(figsize=(6, 6))
for line in scene.lanes.centerlines.values():
    ax.plot(line[:, 0], line[:, 1], color="0.8", lw=0.8)
for t in vehicles:
    xy = t.xy[t.valid]
    ax.plot(xy[:, 0], xy[:, 1], lw=1)
ax.set_aspect("equal"); ax.set_title(f"{scene.name}: lanes (grey) and vehicle tracks")
plt.show()"""),
    new_markdown_cell(
        "## 2. Processing into samples\nThe DataModule processes every scene once into a cache "
        "keyed by the source and processing config; the report counts why candidates were dropped."
    ),
    new_code_cell("""\
dm = instantiate(cfg.data)
dm.prepare_data()
dm.setup()
cache = dm.cache
print("cache:", cache.folder)
print({k: v for k, v in dm.report.items()})"""),
    new_markdown_cell("""\
## 3. Lane processing, step by step
`mtpp.report.figures.lane_steps` re-runs the selection of one cached sample on its scene and keeps the
intermediate steps. Left panel: every lane in grey, lanes within 50 m in the agent's direction (blue) and in
the wrong direction (yellow, removed). Right panel: the middle lane's dividing line with the left/right
regions shaded, the selected left/middle/right lanes from their nearest point `l_a` on, and the virtual
points where a lane was too short and was extended with the next chunk."""),
    new_code_cell("""\
from mtpp.report.figures import lane_steps, load_scene, pick_samples, plot_lane_processing, sample_title

row = pick_samples(cache, 1)[0]
sample_scene = load_scene(cache, cache.sample_id(row)[0])
steps = lane_steps(sample_scene, cache, row)
png = plot_lane_processing(steps, FIG_DIR / f"lanes_{row}.png", sample_title(cache, row))
display(Image(filename=str(png)))"""),
    new_code_cell("""\
sel = steps.selection
for k, name in enumerate(["left", "middle", "right"]):
    print(f"{name:6s} mask={bool(sel.mask[k])!s:5s} lanes stitched={sel.lane_ids[k]}")
print(f"{len(steps.kept)} lanes kept by the direction filter, {len(steps.removed)} removed; "
      f"{len(steps.virtual)} extension step(s)")"""),
    new_markdown_cell(
        "## 4. What the model sees\nA `Batch` holds typed tensors in the sample frame (origin at the current position)."
    ),
    new_code_cell("""\
from mtpp.data.batch import Batch

batch = Batch.collate([dm.dataset("train")[i] for i in range(4)])
for name in ("history", "features", "future", "lanes", "lane_mask", "lane_label", "raster"):
    print(f"{name:10s} {tuple(getattr(batch, name).shape)}")
print("samples per split:", dm.split_sizes())"""),
]

NB2 = [
    new_markdown_cell("""\
# 02 — Predictions and per-horizon errors

Loads an MTPP checkpoint (set `MTPP_NB_CKPT=/path/to/last.ckpt`), or trains a small model first when none is
given, so the notebook runs on its own. It then predicts the test split, compares per-horizon errors with the
constant-velocity baseline, and draws a few predictions. With `MTPP_NB_TINY=1` the model is trained for 3
batches only: the pictures show the mechanics, not a trained model."""),
    new_code_cell(
        SETUP
        + """
CKPT = os.environ.get("MTPP_NB_CKPT")"""
    ),
    new_code_cell("""\
from mtpp.stages import train

if not CKPT:
    run_dir = DATA_DIR / "notebook_runs" / ("tiny" if TINY else "quick")
    extra = [f"paths.output_dir={run_dir}"] + ([] if TINY else ["experiment=quick"])
    train(config(*extra))
    CKPT = str(run_dir / "checkpoints" / "last.ckpt")
print("checkpoint:", CKPT)"""),
    new_code_cell("""\
import torch
from mtpp.baselines.evaluate import baseline_paths
from mtpp.models.module import MTPPModule

model = MTPPModule.load_from_checkpoint(CKPT, map_location="cpu").eval()
dm = instantiate(cfg.data)
dm.prepare_data()
dm.setup("test")
rows, paths, probs, cv, future = [], [], [], [], []
with torch.no_grad():
    for batch in dm.test_dataloader():
        out = model(batch)
        rows.append(batch.index.numpy()); paths.append(out.paths.numpy()); probs.append(out.probs.numpy())
        cv.append(baseline_paths("cv", batch).numpy()); future.append(batch.future.numpy())
rows, paths, probs = np.concatenate(rows), np.concatenate(paths), np.concatenate(probs)
cv, future = np.concatenate(cv), np.concatenate(future)
hp = model.hparams
print(f"{len(rows)} test samples; model: map_encoder={hp.map_encoder}, decoding={hp.decoding}")"""),
    new_markdown_cell(
        "## Per-horizon errors\nADE/FDE of the most probable path at 1–6 s (2 keyframes per second), "
        "the per-step best of the real paths (padded lanes excluded), and the constant-velocity baseline."
    ),
    new_code_cell("""\
top = paths[np.arange(len(paths)), probs.argmax(1)]  # (N, T, 2)
err = np.linalg.norm(top - future, axis=-1)  # (N, T)
err_cv = np.linalg.norm(cv[:, 0] - future, axis=-1)
real = probs > 0  # (N, 3): a padded lane's path has probability 0 and does not exist
err_min = np.where(real[:, :, None], np.linalg.norm(paths - future[:, None], axis=-1), np.inf).min(1)  # (N, T)
steps = np.arange(2, 13, 2) - 1  # keyframe index of 1 s ... 6 s
table = {
    "ADE MTPP": [err[:, : s + 1].mean() for s in steps],
    "FDE MTPP": [err[:, s].mean() for s in steps],
    "FDE CV": [err_cv[:, s].mean() for s in steps],
}
print("horizon   " + "".join(f"{t:>7d}s" for t in range(1, 7)))
for name, vals in table.items():
    print(f"{name:10s}" + "".join(f"{v:8.2f}" for v in vals))
fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 3.5))
for name, vals in table.items():
    a1.plot(range(1, 7), vals, "o-", label=name)
a1.plot(range(1, 7), err_min[:, steps].mean(0), "o--", label="best-of-real-paths distance")
a1.set_xlabel("horizon (s)"); a1.set_ylabel("m"); a1.legend()
a2.hist([err[:, -1], err_cv[:, -1]], bins=30, label=["MTPP", "CV"]); a2.set_xlabel("FDE 6 s (m)"); a2.legend()
plt.show()"""),
    new_markdown_cell(
        "## A few predictions\nThe best and the worst sample by 6 s error, MTPP beside CV "
        "(paths labelled with their probabilities)."
    ),
    new_code_cell("""\
from mtpp.data.samples import frame_to_world
from mtpp.predictions import baseline_predictions, by_row
from mtpp.report.figures import load_scene, plot_predictions, sample_title

a = dm.cache.arrays
for i in (int(err[:, -1].argmin()), int(err[:, -1].argmax())):
    row = int(rows[i])
    world = frame_to_world(paths[i], np.asarray(a["origin"][row]), float(a["rotation"][row]))
    methods = {"MTPP" + (" (3-batch tiny run)" if TINY else ""): (world, probs[i]),
               "CV": by_row(baseline_predictions("cv", dm.cache, [row]), dm.cache, [row])[row]}
    scene = load_scene(dm.cache, dm.cache.sample_id(row)[0])
    png = plot_predictions(dm.cache, row, methods, FIG_DIR / f"pred_{row}.png", scene, sample_title(dm.cache, row))
    display(Image(filename=str(png)))"""),
]


def write(cells, name: str) -> Path:
    nb = new_notebook(
        cells=cells,
        metadata={
            "kernelspec": {"name": "python3", "display_name": "Python 3", "language": "python"},
            "language_info": {"name": "python"},
        },
    )
    path = HERE / name
    nbformat.write(nb, path)
    return path


if __name__ == "__main__":
    print(write(NB1, "01_data_and_lanes.ipynb"))
    print(write(NB2, "02_predictions.ipynb"))
