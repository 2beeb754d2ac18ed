"""Prediction figures for TensorBoard: candidate lanes, history, ground truth and the K paths."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import torch  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402

from mtpp.data.batch import Batch  # noqa: E402

PATH_COLORS = ("tab:red", "tab:green", "tab:purple", "tab:orange", "tab:brown")


def plot_predictions(batch: Batch, paths: torch.Tensor, probs: torch.Tensor, samples: int = 4) -> Figure:
    """One panel per sample (frame coordinates, m). paths (B, K, T, 2), probs (B, K)."""
    n = min(samples, len(batch))
    fig, axes = plt.subplots(1, n, figsize=(4 * n, 4), squeeze=False)
    for i, ax in enumerate(axes[0]):
        lanes, mask = batch.lanes[i].detach().cpu(), batch.lane_mask[i].cpu()
        for lane in lanes[mask]:
            ax.plot(lane[:, 0], lane[:, 1], color="0.7", lw=3, zorder=0)
        hist, fut = batch.history[i].detach().cpu(), batch.future[i].detach().cpu()
        ax.plot(hist[:, 0], hist[:, 1], "b.-", label="history")
        ax.plot(fut[:, 0], fut[:, 1], "k.-", label="ground truth")
        for k, (path, p) in enumerate(zip(paths[i].detach().cpu(), probs[i].detach().cpu())):
            ax.plot(
                path[:, 0],
                path[:, 1],
                ".--",
                color=PATH_COLORS[k % len(PATH_COLORS)],
                label=f"path {k}: p={float(p):.2f}",
            )
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_title(f"index {int(batch.index[i])}")
        ax.legend(fontsize=7, loc="best")
    fig.tight_layout()
    return fig
