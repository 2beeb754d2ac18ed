"""A map-aware physics baseline: constant velocity along the current lane (LANE_CV).

The agent keeps the speed of its last input step and drives along the centreline of its own lane (the middle one of
the sample's left/middle/right selection, with its 80 m extension), starting from its projection onto it. The path is
blended from the constant-velocity path at the start to the lane at the horizon: position(t) = (1 - w) CV(t) + w
lane(t), w = t / horizon, so the first steps keep CV's lateral offset and heading (the lane's start is where the car
is not) and the last ones follow the lane's bends. Nothing is fitted. Agents without a middle lane, or slower than
`min_speed`, get CV (a standing car stands; a slow one's heading says little).
"""

from __future__ import annotations

import numpy as np
import shapely

from mtpp.baselines.physics import constant_velocity

MIDDLE = 1  # the current lane's row in a sample's (left, middle, right) selection
EXTEND = 500.0  # m the last lane segment is prolonged by: beyond any 6 s of driving


def lane_path(lane: np.ndarray, start: np.ndarray, distance: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Points `distance` (B, T) m along polylines `lane` (B, P, 2) (zeros after their last point are padding) from
    the projections of `start` (B, 2), extrapolated along the last segment past the lane's end (shapely's
    line_locate_point / line_interpolate_point on the lane extended by EXTEND); and whether each lane has a
    segment (B,): rows without one get `start`."""
    lane, start, distance = (np.asarray(a, np.float64) for a in (lane, start, distance))
    filled = np.any(lane != 0, axis=-1)
    filled[:, 0] = True  # the first point may lie at the origin
    last = np.where(filled, np.arange(lane.shape[1]), 0).max(axis=1)  # (B,) index of the last real point
    lines, has = [], np.zeros(len(lane), bool)
    for row, n in zip(lane, last):
        pts = row[: n + 1]
        steps = np.diff(pts, axis=0)
        moving = np.flatnonzero(np.linalg.norm(steps, axis=1) > 1e-6)
        if len(moving) == 0:
            lines.append(None)
            continue
        tail = steps[moving[-1]] / np.linalg.norm(steps[moving[-1]])
        lines.append(shapely.LineString(np.vstack([pts, pts[-1] + EXTEND * tail])))
        has[len(lines) - 1] = True
    out = np.repeat(start[:, None], distance.shape[1], axis=1)  # (B, T, 2)
    if has.any():
        ok = np.array([g for g in lines if g is not None])
        s0 = shapely.line_locate_point(ok, shapely.points(start[has]))  # (b,) m along each lane
        at = shapely.line_interpolate_point(ok[:, None], s0[:, None] + distance[has])  # (b, T) points
        out[has] = shapely.get_coordinates(at.ravel()).reshape(-1, distance.shape[1], 2)
    return out, has


def lane_following(
    history: np.ndarray,
    lanes: np.ndarray,
    lane_mask: np.ndarray,
    steps: int = 12,
    dt: float = 0.5,
    min_speed: float = 0.5,  # m/s: slower agents get CV
) -> np.ndarray:
    """(B, steps, 2): LANE_CV for histories (B, H, 2) and the samples' lanes (B, 3, P, 2) and lane_mask (B, 3),
    all in the same frame."""
    cv = constant_velocity(history, steps, dt)  # (B, steps, 2)
    h = np.asarray(history, np.float64)
    if h.shape[1] < 2 or len(h) == 0:
        return cv
    step = np.linalg.norm(h[:, -1] - h[:, -2], axis=-1)  # (B,) m per dt
    distance = step[:, None] * np.arange(1, steps + 1)[None]  # (B, steps) m driven at constant speed
    path, has_segment = lane_path(np.asarray(lanes)[:, MIDDLE], h[:, -1], distance)
    use = np.asarray(lane_mask)[:, MIDDLE].astype(bool) & has_segment & (step >= min_speed * dt)  # (B,)
    w = (np.arange(1, steps + 1) / steps)[None, :, None]  # (1, steps, 1): CV at the start, the lane at the horizon
    return np.where(use[:, None, None], (1 - w) * cv + w * path, cv)
