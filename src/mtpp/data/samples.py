"""Scene -> training samples: smoothing, lane processing, lane label, raster, with drop counts.

A sample is one vehicle at one current keyframe t with `history_steps` past keyframes and
`future_steps` future keyframes, all valid. Everything here is numpy; nothing imports a source.
"""
from __future__ import annotations

from collections import Counter
from dataclasses import asdict, dataclass, field

import numpy as np

from mtpp.data.lane_index import LaneIndex
from mtpp.data.raster import SceneRaster
from mtpp.data.scene import Scene
from mtpp.data.smoothing import smooth_track

# Array names and per-sample shapes written to the cache (N = number of samples).
ARRAY_FIELDS = (
    "history",  # (N, H+1, 2) float32, frame coordinates, current = 0
    "future",  # (N, T, 2) float32
    "lanes",  # (N, 3, P, 2) float32, frame coordinates, zeros where padded
    "lane_mask",  # (N, 3) bool
    "lane_label",  # (N,) int64
    "raster",  # (N, ceil(R*R/8)) uint8, np.packbits of the (R, R) occupancy patch
    "origin",  # (N, 2) float64 world position of the current point
    "rotation",  # (N,) float64 frame -> world rotation (radians)
    "turn",  # (N,) bool, heading change over the future above the threshold
    "scene",  # (N,) int32 index into the scene-name table
    "instance",  # (N,) int32 index into the instance table
    "keyframe",  # (N,) int32 current keyframe index in the scene
)


@dataclass(frozen=True)
class ProcessConfig:
    """Every knob of the pre-processing; its dict is part of the cache key."""

    history_steps: int = 4  # past keyframes (2 s at 2 Hz) besides the current one
    future_steps: int = 12  # future keyframes (6 s), all must be valid
    frame: str = "translation"  # "translation" (paper) | "heading" (agent heading along +x)
    smoothing: bool = True  # Kalman/RTS smoothing of every vehicle track
    smoothing_kwargs: dict = field(default_factory=dict)  # noise levels for smooth_track
    max_angle_deg: float = 30.0  # direction filter threshold
    points_ahead: int = 17  # lane points after the nearest one (18 in all, 85 m)
    spacing: float = 5.0  # m between lane centre points
    on_lane_distance: float = 2.0  # m, agents farther from every lane are dropped
    lane_radius: float = 20.0  # m, surrounding lanes have a centre point this close
    extension: str = "geometric"  # "geometric" (paper) | "graph" (follow successors)
    max_join_distance: float = 10.0  # m, extension candidates need a point this close to the virtual point
    min_side_offset: float = 1.5  # m, side lanes closer than this to the middle lane's line are not side lanes
    raster_size: int = 64  # pixels per side of the drivable-area patch (0 = no raster)
    raster_extent: float = 128.0  # m covered by a patch side (6 s reach at 50 km/h is ~83 m)
    raster_resolution: float = 0.5  # m per cell of the pre-rasterised scene grid
    turn_threshold_deg: float = 30.0  # heading change over the future that makes a "turn"
    min_direction_speed: float = 1.0  # m/s; slower agents take their direction from the annotated heading

    def __post_init__(self) -> None:
        if self.frame not in ("translation", "heading"):
            raise ValueError(f"data.frame must be 'translation' or 'heading', got {self.frame!r}")
        if self.extension not in ("geometric", "graph"):
            raise ValueError(f"data.extension must be 'geometric' or 'graph', got {self.extension!r}")

    def to_dict(self) -> dict:
        return asdict(self)


def rotate(points: np.ndarray, angle: float) -> np.ndarray:
    """Rotate (..., 2) points CCW by `angle` radians."""
    c, s = np.cos(angle), np.sin(angle)
    return points @ np.array([[c, s], [-s, c]], dtype=points.dtype)


def frame_to_world(points: np.ndarray, origin: np.ndarray, rotation) -> np.ndarray:
    """Frame -> world, the inverse of the sample frame: world = R(rotation) @ p + origin.

    points (N, ..., 2) with origin (N, 2) and rotation (N,), or one sample: (..., 2), (2,), a float.
    """
    p = np.asarray(points, np.float64)
    rot, o = np.asarray(rotation, np.float64), np.asarray(origin, np.float64)
    lead = rot.shape + (1,) * (p.ndim - 1 - rot.ndim)  # broadcast one angle per sample over its points
    c, s = np.cos(rot).reshape(lead), np.sin(rot).reshape(lead)
    world = np.stack([c * p[..., 0] - s * p[..., 1], s * p[..., 0] + c * p[..., 1]], -1)
    return world + o.reshape(o.shape[:-1] + (1,) * (p.ndim - o.ndim) + (2,))


def heading_change(history: np.ndarray, future: np.ndarray, headings: tuple[float, float] | None = None) -> float:
    """Absolute heading change (radians) between now and the end of the future.

    Uses the annotated headings (now, end) when both are finite: displacement directions of a stopped
    car are noise. Otherwise the directions of the last history step and the last future step.
    """
    if headings is not None and np.isfinite(headings).all():
        a = headings[1] - headings[0]
    else:
        d0 = history[-1] - history[-2]
        d1 = future[-1] - future[-2]
        a = np.arctan2(d1[1], d1[0]) - np.arctan2(d0[1], d0[0])
    return float(abs((a + np.pi) % (2 * np.pi) - np.pi))


def agent_direction(xy: np.ndarray, heading: np.ndarray, t: int, min_step: float) -> np.ndarray:
    """The paper's X_t = p_t - p_{t-1}; for a (nearly) stopped agent, whose displacement is noise, the unit
    vector of its annotated heading instead (zero, i.e. no direction filtering, if that is unknown)."""
    d = xy[t] - xy[t - 1]
    if np.hypot(*d) >= min_step:
        return d
    h = heading[t]
    return np.array([np.cos(h), np.sin(h)]) if np.isfinite(h) else np.zeros(2)


def polyline_distance(points: np.ndarray, line: np.ndarray) -> np.ndarray:
    """Distance of each point (M, 2) to the polyline (P, 2), P >= 2 -> (M,)."""
    a, b = line[:-1], line[1:]  # (S, 2)
    ab = b - a
    denom = np.maximum((ab**2).sum(-1), 1e-12)  # (S,)
    t = np.clip(((points[:, None] - a[None]) * ab[None]).sum(-1) / denom, 0.0, 1.0)  # (M, S)
    closest = a[None] + t[..., None] * ab[None]  # (M, S, 2)
    return np.sqrt(((points[:, None] - closest) ** 2).sum(-1)).min(axis=1)


def lane_label(future: np.ndarray, lanes: np.ndarray, mask: np.ndarray) -> int:
    """Index of the unmasked lane whose centreline is nearest the future (mean point distance)."""
    costs = [polyline_distance(future, lanes[i]).mean() if mask[i] else np.inf for i in range(len(mask))]
    return int(np.argmin(costs))


def scene_bounds(scene: Scene, margin: float) -> tuple[float, float, float, float]:
    pts = np.concatenate([t.xy[t.valid] for t in scene.tracks.values() if t.valid.any()] or [np.zeros((1, 2))])
    pts = pts[np.isfinite(pts).all(1)]
    if len(pts) == 0:
        pts = np.zeros((1, 2))
    return (pts[:, 0].min() - margin, pts[:, 1].min() - margin, pts[:, 0].max() + margin, pts[:, 1].max() + margin)


def sample_row(xy: np.ndarray, heading: np.ndarray, t: int, sel, cfg: ProcessConfig) -> dict:
    """The cached values of one kept sample at keyframe t of a (smoothed) track, given its lane selection."""
    H, T = cfg.history_steps, cfg.future_steps
    pos, hist, fut = xy[t], xy[t - H : t + 1], xy[t + 1 : t + 1 + T]
    rot = 0.0
    if cfg.frame == "heading":
        d = xy[t] - xy[t - 1]
        rot = float(np.arctan2(d[1], d[0])) if np.hypot(*d) > 1e-3 else float(np.nan_to_num(heading[t]))
    fut_f = rotate(fut - pos, -rot)
    lanes_f = np.where(sel.mask[:, None, None], rotate(sel.points - pos, -rot), 0.0)
    yaw = (float(heading[t]), float(heading[t + T]))
    return {
        "history": rotate(hist - pos, -rot), "future": fut_f, "lanes": lanes_f, "lane_mask": sel.mask,
        "lane_label": lane_label(fut_f, lanes_f, sel.mask), "origin": pos, "rotation": rot,
        "turn": heading_change(hist, fut, yaw) > np.deg2rad(cfg.turn_threshold_deg),
    }


def process_scene(scene: Scene, cfg: ProcessConfig) -> tuple[dict[str, np.ndarray], list[str], Counter]:
    """Turn one scene into sample arrays. Returns (arrays, instance ids, drop counts)."""
    counts: Counter = Counter()
    H, T = cfg.history_steps, cfg.future_steps
    index = LaneIndex(scene.lanes.centerlines, scene.lanes.successors, spacing=cfg.spacing)
    counts["lanes_unusable"] += len(index.skipped)
    raster = None
    if cfg.raster_size > 0 and scene.drivable is not None:
        raster = SceneRaster(scene.drivable, scene_bounds(scene, cfg.raster_extent), cfg.raster_resolution)
    rows: dict[str, list] = {k: [] for k in ARRAY_FIELDS if k not in ("scene", "raster")}
    instances: list[str] = []
    for inst, track in scene.tracks.items():
        if not track.is_vehicle or track.category == "vehicle.ego":
            counts["tracks_not_vehicle"] += 1
            continue
        finite = track.valid & np.isfinite(track.xy).all(1)
        counts["points_not_finite"] += int((track.valid & ~finite).sum())
        counts["tracks_vehicle"] += 1
        xy = smooth_track(track.xy, finite, scene.dt, enabled=cfg.smoothing, **cfg.smoothing_kwargs)
        window = np.convolve(finite.astype(int), np.ones(H + 1 + T, int), "valid") == H + 1 + T  # (T-H-T_f,)
        inst_idx = len(instances)
        instances.append(inst)
        for t in np.flatnonzero(window) + H:
            counts["candidates"] += 1
            pos = xy[t]
            direction = agent_direction(xy, track.heading, t, cfg.min_direction_speed * scene.dt)
            sel, reason = index.select(
                pos, direction, max_angle_deg=cfg.max_angle_deg, points_ahead=cfg.points_ahead,
                on_lane_distance=cfg.on_lane_distance, extension=cfg.extension, radius=cfg.lane_radius,
                max_join_distance=cfg.max_join_distance, min_side_offset=cfg.min_side_offset,
            )
            if sel is None:
                counts[f"dropped_{reason}"] += 1
                continue
            for k, v in sample_row(xy, track.heading, t, sel, cfg).items():
                rows[k].append(v)
            rows["instance"].append(inst_idx)
            rows["keyframe"].append(t)
    n = len(rows["history"])
    counts["kept"] += n
    arrays = _stack(rows, cfg)
    R = cfg.raster_size
    if raster is not None and n:
        patches = raster.patches(arrays["origin"], arrays["rotation"], size=R, extent_m=cfg.raster_extent)  # (N, R, R)
        arrays["raster"] = np.packbits(patches.reshape(n, -1).astype(bool), axis=1)
    else:
        arrays["raster"] = np.zeros((n, (R * R + 7) // 8), np.uint8)
        if R > 0 and scene.drivable is None:
            counts["samples_without_drivable_area"] += n
    return arrays, instances, counts


def _stack(rows: dict[str, list], cfg: ProcessConfig) -> dict[str, np.ndarray]:
    H, T, P = cfg.history_steps + 1, cfg.future_steps, cfg.points_ahead + 1
    shapes = {"history": (H, 2), "future": (T, 2), "lanes": (3, P, 2), "lane_mask": (3,), "origin": (2,)}
    dtypes = {
        "history": np.float32, "future": np.float32, "lanes": np.float32, "lane_mask": bool,
        "lane_label": np.int64, "origin": np.float64, "rotation": np.float64, "turn": bool,
        "instance": np.int32, "keyframe": np.int32,
    }
    out = {}
    for k, dt in dtypes.items():
        v = rows[k]
        out[k] = np.asarray(v, dtype=dt) if v else np.zeros((0, *shapes.get(k, ())), dt)
    return out
