"""The paper's augmentation, on the fly: rotation by k*15 degrees and turn upsampling by index repetition."""

from __future__ import annotations

import numpy as np

ROTATION_STEP_DEG = 15.0  # the paper rotates by 0..345 degrees in 15 degree steps (24x)


def rotation_angle(draw: int, step_deg: float = ROTATION_STEP_DEG) -> float:
    """Map a random integer `draw` to a multiple of `step_deg` in [0, 360), in radians."""
    k = draw % int(round(360.0 / step_deg))
    return float(np.deg2rad(k * step_deg))


def upsample_indices(rows: np.ndarray, turn: np.ndarray, factor: int) -> np.ndarray:
    """Repeat the turning rows `factor` times in all (factor 1 = no upsampling). Only indices grow."""
    if factor < 1:
        raise ValueError(f"turn upsampling factor must be >= 1, got {factor}")
    turning = rows[turn[rows]]
    return np.concatenate([rows] + [turning] * (factor - 1)) if factor > 1 else rows
