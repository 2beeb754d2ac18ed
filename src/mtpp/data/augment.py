"""Augmentation, on the fly: the paper's rotation by k*15 degrees and turn upsampling by index repetition, and
(beyond the paper, off by default) a random spatial scale of the whole sample, which covers speeds the training
data lacks: history, future and lanes scaled by s are the same manoeuvre driven s times as fast on a road s times
as large (speeds and accelerations x s, curvature / s); and a random mirror image (y -> -y), which turns
right-hand traffic into left-hand traffic (nuScenes drives on the right in Boston, on the left in Singapore)."""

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


LANE_MIRROR = np.array([2, 1, 0])  # lane slots (left, middle, right) of a mirrored sample: left <-> right


def mirrored(draw: int, p: float) -> bool:
    """Whether the sample of random integer `draw` is mirrored (probability p); independent of the rotation
    and the scale of the same draw."""
    return p > 0 and bool(np.random.default_rng([int(draw), 2]).random() < p)


def mirror_sample(
    hist: np.ndarray, fut: np.ndarray, lanes: np.ndarray, mask: np.ndarray, label: int, raster: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, int, np.ndarray]:
    """The sample reflected about its frame's x axis (y -> -y): hist (H, 2), fut (T, 2), lanes (3, P, 2) with
    their mask (3,) and label, raster (R, R) (rows run along -y, so they flip; (0, 0) = none). The left and
    right lanes swap slots, so the label follows its lane."""
    flip = np.array([1.0, -1.0], dtype=hist.dtype)
    patch = np.ascontiguousarray(raster[::-1]) if raster.size else raster
    return hist * flip, fut * flip, (lanes * flip)[LANE_MIRROR], mask[LANE_MIRROR], int(LANE_MIRROR[label]), patch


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
