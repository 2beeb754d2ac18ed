"""Augmentation, on the fly: the paper's rotation by k*15 degrees and turn upsampling by index repetition, and
(beyond the paper, off by default) a random spatial scale of the whole sample, which covers speeds the training
data lacks: history, future and lanes scaled by s are the same manoeuvre driven s times as fast on a road s times
as large (speeds and accelerations x s, curvature / s)."""

from __future__ import annotations

import numpy as np

ROTATION_STEP_DEG = 15.0  # the paper rotates by 0..345 degrees in 15 degree steps (24x)


def rotation_angle(draw: int, step_deg: float = ROTATION_STEP_DEG) -> float:
    """Map a random integer `draw` to a multiple of `step_deg` in [0, 360), in radians."""
    k = draw % int(round(360.0 / step_deg))
    return float(np.deg2rad(k * step_deg))


def scale_factor(draw: int, low: float, high: float) -> float:
    """Map a random integer `draw` to a scale in [low, high], log-uniform (as likely to halve as to double);
    independent of `rotation_angle(draw)`, which uses the draw's residue mod 24."""
    u = np.random.default_rng([int(draw), 1]).random()
    return float(np.exp(np.log(low) + u * (np.log(high) - np.log(low))))


def scale_patch(patch: np.ndarray, s: float) -> np.ndarray:
    """(R, R) raster patch centred on the agent, magnified s times about its centre (nearest cell)."""
    R = patch.shape[0]
    c = (R - 1) / 2.0
    idx = np.clip(np.round(c + (np.arange(R) - c) / s), 0, R - 1).astype(np.int64)
    return patch[np.ix_(idx, idx)]


def upsample_indices(rows: np.ndarray, turn: np.ndarray, factor: int) -> np.ndarray:
    """Repeat the turning rows `factor` times in all (factor 1 = no upsampling). Only indices grow."""
    if factor < 1:
        raise ValueError(f"turn upsampling factor must be >= 1, got {factor}")
    turning = rows[turn[rows]]
    return np.concatenate([rows] + [turning] * (factor - 1)) if factor > 1 else rows
