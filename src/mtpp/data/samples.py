"""Scene -> training samples: causal input positions, lane processing, lane label, raster, with drop counts.

A sample is one vehicle at one current keyframe t with `history_steps` past keyframes and
`future_steps` future keyframes, all valid. Its inputs (history, position, direction X_t, lanes, frame,
raster) come from `sample_inputs`, which is handed only the track up to t, so they cannot see the future;
training, the Predictor and the figures share it. The target (future) is the raw annotation by default.
The drop counts also say how many dropped (and kept) candidates move more than `MOVING_REPORT_M` in their
future (`dropped_moving_<reason>`, `kept_moving`): a report only, computed after the selection.
Everything here is numpy; nothing imports a source.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import asdict, dataclass, field

import numpy as np

from mtpp.data.lane_geometry import SELECT_RULES
from mtpp.data.lane_index import LaneIndex
from mtpp.data.raster import SceneRaster
from mtpp.data.smoothing import INPUT_MODES, input_positions, smooth_track
from mtpp.domain import Scene
from mtpp.errors import SettingError
from mtpp.rules import check_fields, integer, number, one_of, positive, setting

MOVING_REPORT_M = 3.0  # m over the 6 s future: a "moving" candidate in the report's *_moving_* counts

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

    history_steps: int = setting(4, integer(1))  # past keyframes (2 s at 2 Hz) besides the current one
    future_steps: int = setting(12, integer(1))  # future keyframes (6 s), all must be valid
    # "translation" (paper) | "heading" (agent heading along +x)
    frame: str = setting("translation", one_of("translation", "heading"))
    # input positions: "filter" (causal Kalman) | "none" (raw) | "track" (RTS, leaks!)
    smoothing: str = setting("filter", one_of(*INPUT_MODES, False))
    smoothing_kwargs: dict = field(default_factory=dict)  # noise levels of the Kalman model (smoothing.py)
    # future the model learns and is scored on: "raw" annotations | "smoothed" (RTS)
    target: str = setting("raw", one_of("raw", "smoothed"))
    max_angle_deg: float = setting(30.0, SELECT_RULES["max_angle_deg"])  # direction filter threshold
    points_ahead: int = setting(17, integer(1))  # lane points after the nearest one (18 in all, 85 m)
    spacing: float = setting(5.0, SELECT_RULES["spacing"])  # m between lane centre points
    # m, agents farther from every lane are dropped
    on_lane_distance: float = setting(2.0, SELECT_RULES["on_lane_distance"])
    # "region" (in a lane polygon or near a full-resolution centreline) | "centreline"
    on_lane: str = setting("region", SELECT_RULES["on_lane"])
    # m, with on_lane=region: tolerance for an agent moving now (from its past)
    moving_lane_distance: float = setting(3.5, SELECT_RULES["moving_lane_distance"])
    extension_backtrack: bool = True  # try the next candidate when a continuation ends short (False = paper)
    # a side lane that cannot be extended: "mask" it | "drop" the agent (paper)
    unextendable_side: str = setting("mask", SELECT_RULES["unextendable_side"])
    lane_radius: float = setting(20.0, SELECT_RULES["radius"])  # m, surrounding lanes have a centre point this close
    # "geometric" (paper) | "graph" (follow successors)
    extension: str = setting("geometric", SELECT_RULES["extension"])
    # m, extension candidates need a point this close to the virtual point
    max_join_distance: float = setting(10.0, SELECT_RULES["max_join_distance"])
    # extension candidates may turn the lane by at most this at the join (180 = paper)
    max_join_angle_deg: float = setting(90.0, SELECT_RULES["max_join_angle_deg"])
    # m, side lanes closer than this to the middle lane's line are not side lanes
    min_side_offset: float = setting(1.5, number(0))
    raster_size: int = setting(64, integer(0))  # pixels per side of the drivable-area patch (0 = no raster)
    raster_extent: float = setting(128.0, positive())  # m covered by a patch side (6 s reach at 50 km/h is ~83 m)
    raster_resolution: float = setting(0.5, positive())  # m per cell of the pre-rasterised scene grid
    turn_threshold_deg: float = setting(30.0, number(0, 180))  # heading change over the future that makes a "turn"
    # m/s; slower agents take their direction from the annotated heading
    min_direction_speed: float = setting(1.0, number(0))

    def __post_init__(self) -> None:
        if self.smoothing is False:  # YAML `false`, the old switch: raw inputs
            object.__setattr__(self, "smoothing", "none")
        if self.smoothing not in INPUT_MODES:
            raise ValueError(
                f"data.process.smoothing must be one of {list(INPUT_MODES)}, got {self.smoothing!r} "
                f"('true' used to mean whole-track smoothing, which leaks the future: say 'track' "
                f"to get it, or 'filter' for the causal default)"
            )
        check_fields(self, "data.process.", SettingError, skip=("smoothing",))

    def to_dict(self) -> dict:
        return asdict(self)

    @property
    def leaks_future(self) -> bool:
        """True for the paper-literal whole-track smoothing, whose inputs depend on later positions."""
        return self.smoothing == "track"

    def select_kwargs(self) -> dict:
        """The lane-selection knobs, as `LaneIndex.select` / `select_lanes` take them."""
        return dict(
            max_angle_deg=self.max_angle_deg,
            points_ahead=self.points_ahead,
            on_lane_distance=self.on_lane_distance,
            extension=self.extension,
            radius=self.lane_radius,
            max_join_distance=self.max_join_distance,
            min_side_offset=self.min_side_offset,
            on_lane=self.on_lane,
            moving_lane_distance=self.moving_lane_distance,
            backtrack=bool(self.extension_backtrack),
            unextendable_side=self.unextendable_side,
            max_join_angle_deg=self.max_join_angle_deg,
        )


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


def heading_change(
    history: np.ndarray, future: np.ndarray, headings: tuple[float, float] | None = None, min_step: float = 0.0
) -> float:
    """Absolute heading change (radians) between now and the end of the future.

    Uses the annotated headings (now, end) when both are finite: displacement directions of a stopped
    car are noise. Otherwise the directions of the last history step and the last future step; if either
    step is shorter than `min_step` m (a stopped car without a heading), there is no direction: 0.
    """
    if headings is not None and np.isfinite(headings).all():
        a = headings[1] - headings[0]
    else:
        d0 = history[-1] - history[-2]
        d1 = future[-1] - future[-2]
        if min(np.hypot(*d0), np.hypot(*d1)) < min_step:
            return 0.0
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


RASTER_LATTICE_M = 64.0  # m; raster grids start and end on this lattice (a multiple of every resolution used)


def scene_bounds(scene: Scene, margin: float) -> tuple[float, float, float, float]:
    """Bounds of the scene's raster grid: every track point plus `margin`, snapped outwards to a fixed
    lattice, so that cell boundaries (and so every patch) do not move when positions elsewhere in the scene
    change: a sample's raster must not depend on where cars are in the future."""
    pts = np.concatenate([t.xy[t.valid] for t in scene.tracks.values() if t.valid.any()] or [np.zeros((1, 2))])
    pts = pts[np.isfinite(pts).all(1)]
    if len(pts) == 0:
        pts = np.zeros((1, 2))
    lo = np.floor((pts.min(0) - margin) / RASTER_LATTICE_M) * RASTER_LATTICE_M
    hi = np.ceil((pts.max(0) + margin) / RASTER_LATTICE_M) * RASTER_LATTICE_M
    return (float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1]))


@dataclass(frozen=True)
class SampleInputs:
    """What a sample's inputs are made of, all known at its current keyframe."""

    position: np.ndarray  # (2,) world position p_t (the frame origin)
    rotation: float  # frame -> world rotation (radians), 0 in the translation frame
    direction: np.ndarray  # (2,) X_t used by the direction filter
    history: np.ndarray  # (H+1, 2) world positions, oldest first, last = p_t
    selection: object  # LaneSelection: (3, P, 2) world points, (3,) mask, lane ids


def frame_rotation(xy: np.ndarray, heading: np.ndarray, t: int, cfg: ProcessConfig) -> float:
    """Frame -> world rotation of the sample at t: 0 in the translation frame; in the heading frame the motion
    direction p_t - p_{t-1}, or the annotated heading of a stopped car. Reads rows <= t only."""
    if cfg.frame != "heading":
        return 0.0
    d = xy[t] - xy[t - 1]
    return float(np.arctan2(d[1], d[0])) if np.hypot(*d) > 1e-3 else float(np.nan_to_num(heading[t]))


def sample_inputs(
    xy_past: np.ndarray, heading_past: np.ndarray, index: LaneIndex, cfg: ProcessConfig, dt: float
) -> tuple[SampleInputs | None, str | None]:
    """Inputs of the sample whose current keyframe is the LAST row of `xy_past` (input positions, see
    `input_positions`) and `heading_past` (annotated headings, rad). Rows after now are never passed in,
    so nothing here can depend on them. Returns (inputs, None) or (None, drop reason)."""
    t, H = len(xy_past) - 1, cfg.history_steps
    if t < max(H, 1):
        return None, "history_too_short"
    pos = xy_past[t]
    direction = agent_direction(xy_past, heading_past, t, cfg.min_direction_speed * dt)
    moving = bool(np.hypot(*(xy_past[t] - xy_past[t - 1])) >= cfg.min_direction_speed * dt)  # now, from the past
    sel, reason = index.select(pos, direction, moving=moving, **cfg.select_kwargs())
    if sel is None:
        return None, reason
    return SampleInputs(pos, frame_rotation(xy_past, heading_past, t, cfg), direction, xy_past[t - H :], sel), None


def frame_inputs(s: SampleInputs) -> tuple[np.ndarray, np.ndarray]:
    """(history (H+1, 2), lanes (3, P, 2) zeros where padded) in the sample frame."""
    lanes = np.where(s.selection.mask[:, None, None], rotate(s.selection.points - s.position, -s.rotation), 0.0)
    return rotate(s.history - s.position, -s.rotation), lanes


def sample_row(
    s: SampleInputs, future: np.ndarray, headings: tuple[float, float], cfg: ProcessConfig, dt: float = 0.5
) -> dict:
    """The cached values of one kept sample: its inputs plus the target `future` (T, 2) world positions and
    the annotated headings (now, end of future), which only the turn label (upsampling) uses."""
    fut_f = rotate(future - s.position, -s.rotation)
    hist_f, lanes_f = frame_inputs(s)
    mask = s.selection.mask
    return {
        "history": hist_f,
        "future": fut_f,
        "lanes": lanes_f,
        "lane_mask": mask,
        "lane_label": lane_label(fut_f, lanes_f, mask),
        "origin": s.position,
        "rotation": s.rotation,
        "turn": heading_change(s.history, future, headings, cfg.min_direction_speed * dt)
        > np.deg2rad(cfg.turn_threshold_deg),
    }


def track_series(track, dt: float, cfg: ProcessConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(finite (T,) bool, input positions (T, 2), target positions (T, 2)) of one track."""
    finite = track.valid & np.isfinite(track.xy).all(1)
    xy_in = input_positions(track.xy, finite, dt, cfg.smoothing, **cfg.smoothing_kwargs)
    raw = np.asarray(track.xy, dtype=np.float64)
    xy_target = raw if cfg.target == "raw" else smooth_track(raw, finite, dt, **cfg.smoothing_kwargs)
    return finite, xy_in, xy_target


def moved(xy: np.ndarray, t: int, steps: int) -> bool:
    """Whether the (raw) track moves more than MOVING_REPORT_M between keyframe t and t + steps (report only)."""
    return bool(np.hypot(*(xy[t + steps] - xy[t])) > MOVING_REPORT_M)


def process_scene(scene: Scene, cfg: ProcessConfig) -> tuple[dict[str, np.ndarray], list[str], Counter]:
    """Turn one scene into sample arrays. Returns (arrays, instance ids, drop counts)."""
    counts: Counter = Counter()
    H, T = cfg.history_steps, cfg.future_steps
    index = LaneIndex(
        scene.lanes.centerlines, scene.lanes.successors, spacing=cfg.spacing, polygons=scene.lanes.polygons
    )
    counts["lanes_unusable"] += len(index.skipped)
    raster = None
    if cfg.raster_size > 0 and scene.drivable is not None:
        raster = SceneRaster(scene.drivable, scene_bounds(scene, cfg.raster_extent), cfg.raster_resolution)
    rows: dict[str, list] = {k: [] for k in ARRAY_FIELDS if k not in ("scene", "raster")}
    instances: list[str] = []
    for inst, track in scene.tracks.items():
        if not track.is_other_vehicle:
            counts["tracks_not_vehicle"] += 1
            continue
        finite, xy_in, xy_target = track_series(track, scene.dt, cfg)
        counts["points_not_finite"] += int((track.valid & ~finite).sum())
        counts["tracks_vehicle"] += 1
        window = np.convolve(finite.astype(int), np.ones(H + 1 + T, int), "valid") == H + 1 + T  # (T-H-T_f,)
        inst_idx = len(instances)
        instances.append(inst)
        for t in np.flatnonzero(window) + H:
            counts["candidates"] += 1
            s, reason = sample_inputs(xy_in[: t + 1], track.heading[: t + 1], index, cfg, scene.dt)
            if s is None:
                counts[f"dropped_{reason}"] += 1
                if moved(track.xy, t, T):  # report only: it reads the future, the selection never does
                    counts[f"dropped_moving_{reason}"] += 1
                continue
            counts["kept_moving"] += int(moved(track.xy, t, T))
            row = sample_row(
                s, xy_target[t + 1 : t + 1 + T], (float(track.heading[t]), float(track.heading[t + T])), cfg, scene.dt
            )
            for k, v in row.items():
                rows[k].append(v)
            rows["instance"].append(inst_idx)
            rows["keyframe"].append(t)
    n = len(rows["history"])
    counts["kept"] += n
    arrays = stack_rows(rows, cfg)
    R = cfg.raster_size
    if raster is not None and n:
        patches = raster.patches(arrays["origin"], arrays["rotation"], size=R, extent_m=cfg.raster_extent)  # (N, R, R)
        arrays["raster"] = np.packbits(patches.reshape(n, -1).astype(bool), axis=1)
    else:
        arrays["raster"] = np.zeros((n, (R * R + 7) // 8), np.uint8)
        if R > 0 and scene.drivable is None:
            counts["samples_without_drivable_area"] += n
    return arrays, instances, counts


def stack_rows(rows: dict[str, list], cfg: ProcessConfig) -> dict[str, np.ndarray]:
    """The per-sample rows (`sample_row` values, by array name) as the cache's ARRAY_FIELDS arrays."""
    H, T, P = cfg.history_steps + 1, cfg.future_steps, cfg.points_ahead + 1
    shapes = {"history": (H, 2), "future": (T, 2), "lanes": (3, P, 2), "lane_mask": (3,), "origin": (2,)}
    dtypes = {
        "history": np.float32,
        "future": np.float32,
        "lanes": np.float32,
        "lane_mask": bool,
        "lane_label": np.int64,
        "origin": np.float64,
        "rotation": np.float64,
        "turn": bool,
        "instance": np.int32,
        "keyframe": np.int32,
    }
    out = {}
    for k, dt in dtypes.items():
        v = rows[k]
        out[k] = np.asarray(v, dtype=dt) if v else np.zeros((0, *shapes.get(k, ())), dt)
    return out
