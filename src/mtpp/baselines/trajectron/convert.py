"""Our `mtpp.domain.Scene` -> Trajectron++ `Environment` / `Scene` / `Node`, at dt 0.5 s.

Two layers. The first is plain numpy (no `trajectron` import, tested on its own):

- `scene_arrays(scene)`: every vehicle track (category vehicle.*, not 'vehicle.ego') goes through
  our pipeline's `input_positions` (default: the causal forward Kalman filter, per contiguous valid segment,
  so the history Trajectron++ sees at t uses only observations up to t, as MTPP's; this replaces
  process_data.py's NonlinearKinematicBicycle Kalman filter), then each contiguous finite-valid segment of >= 2
  keyframes becomes one node (process_data.py drops occluded tracks instead; we keep each run). Node id = the
  instance token, or `token#start` when a track has several segments.
- `vehicle_state(xy, heading, dt)`: the 12 columns of `config.VEHICLE_COLUMNS` exactly as process_data.py
  builds them: velocity/acceleration = first differences / dt (first row repeats the first difference,
  as `derivative_of`), heading x/y = unit velocity where |v| > 1 m/s else 0, heading '°' = the yaw in
  radians (annotation yaw; NaN filled from the velocity direction, then the last earlier known yaw), 'd°' =
  derivative of the unwrapped yaw. Every row depends on positions up to its own keyframe only (differences look
  back; the first row repeats the first difference, which lies inside any 2 s history). process_data.py's "not
  moving" rule (a track whose whole path is shorter than 1 m is held at its first position) decides from the
  future, so `scene_arrays` leaves it off (`hold_stationary=True` restores it).
- Positions are scene-local: world minus `offset`, predictions are shifted back by it. process_data.py's offset
  is round(min - 50 m) over the whole scene, which depends on the future, and the package pads a neighbour's
  missing history rows with 0 in these local coordinates, so that offset would let later positions change
  earlier inputs. Ours is round(min - 50 m) over the positions of the scene's *first* keyframe with a vehicle,
  which lies in the past of every sample (a sample's vehicle is present 2 s before its current keyframe).
- `curvature_multiplier`: process_data.py's node frequency multiplier (3 * floor(total / count) for
  paths with curvature > 0.2 or > 0.1, running counts over the nodes seen so far), used in training only.

The second layer (`to_environment`) builds the package's objects and needs `compat.load()`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from mtpp.baselines.trajectron.config import (
    ATTENTION_RADIUS_VEHICLE,
    AUGMENT_ANGLES_DEG,
    DT,
    VEHICLE_COLUMNS,
    standardization,
)
from mtpp.data.smoothing import input_positions, valid_segments
from mtpp.domain import EGO_CATEGORY, Scene

STATIONARY_PATH_M = 1.0  # process_data.py: path length below this -> "not moving"
HEADING_MIN_SPEED = 1.0  # m/s, process_data.py: heading x/y only where |v| > 1


@dataclass
class NodeArrays:
    node_id: str  # unique within the scene
    instance: str  # our track id
    first_timestep: int  # keyframe index of data[0]
    data: np.ndarray  # (n, 12) float64 in VEHICLE_COLUMNS order, scene-local metres
    frequency_multiplier: int = 1


@dataclass
class SceneArrays:
    name: str
    num_steps: int
    dt: float
    offset: np.ndarray  # (2,) world = local + offset
    nodes: list[NodeArrays] = field(default_factory=list)


def is_target_vehicle(category: str) -> bool:
    return category.startswith("vehicle.") and category != EGO_CATEGORY


def derivative(x: np.ndarray, dt: float) -> np.ndarray:
    """First difference / dt with the first value repeated (Trajectron++'s `derivative_of`, no NaNs)."""
    x = np.asarray(x, dtype=np.float64)
    if len(x) < 2:
        return np.zeros_like(x)
    return np.ediff1d(x, to_begin=x[1] - x[0]) / dt


def wrap_angle(a: np.ndarray) -> np.ndarray:
    return (np.asarray(a, dtype=np.float64) + np.pi) % (2.0 * np.pi) - np.pi


def fill_heading(heading: np.ndarray, vx: np.ndarray, vy: np.ndarray) -> np.ndarray:
    """Yaw with NaNs replaced by the velocity direction (where moving), then by the last known earlier value
    (0 before the first one): causal, a row never takes a later row's yaw."""
    h = np.asarray(heading, dtype=np.float64).copy()
    bad = ~np.isfinite(h)
    moving = np.hypot(vx, vy) > 0.1
    h[bad & moving] = np.arctan2(vy, vx)[bad & moving]
    ok = np.isfinite(h)
    last = np.maximum.accumulate(np.where(ok, np.arange(len(h)), -1))  # index of the last known yaw <= row
    h = np.where(last >= 0, h[np.maximum(last, 0)], 0.0)
    return wrap_angle(h)


def path_length(xy: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(xy, axis=0), axis=1).sum()) if len(xy) > 1 else 0.0


def vehicle_state(xy: np.ndarray, heading: np.ndarray, dt: float = DT, *, hold_stationary: bool = True) -> np.ndarray:
    """(n, 12) node data in VEHICLE_COLUMNS order from positions (n, 2) and yaw (n,) radians (NaN allowed)."""
    xy = np.asarray(xy, dtype=np.float64)
    heading = np.asarray(heading, dtype=np.float64)
    vx0, vy0 = derivative(xy[:, 0], dt), derivative(xy[:, 1], dt)
    yaw = fill_heading(heading, vx0, vy0)
    if hold_stationary and path_length(xy) < STATIONARY_PATH_M:
        xy = np.repeat(xy[:1], len(xy), axis=0)
        yaw = np.repeat(yaw[:1], len(yaw))
    x, y = xy[:, 0], xy[:, 1]
    vx, vy = derivative(x, dt), derivative(y, dt)
    ax, ay = derivative(vx, dt), derivative(vy, dt)
    v = np.stack([vx, vy], axis=-1)
    vnorm = np.linalg.norm(v, axis=-1, keepdims=True)
    hv = np.divide(v, vnorm, out=np.zeros_like(v), where=vnorm > HEADING_MIN_SPEED)
    dyaw = derivative(np.unwrap(yaw), dt)
    cols = [x, y, vx, vy, ax, ay, hv[:, 0], hv[:, 1], yaw, dyaw, vnorm[:, 0], np.hypot(ax, ay)]
    return np.stack(cols, axis=-1)


def trajectory_curvature(xy: np.ndarray) -> tuple[float, float]:
    """(path length / end-to-end distance - 1, path length), process_data.py's `trajectory_curvature`."""
    dist = float(np.linalg.norm(xy[-1] - xy[0]))
    pl = path_length(xy)
    if np.isclose(dist, 0.0):
        return 0.0, 0.0
    return pl / dist - 1.0, pl


class CurvatureCounter:
    """process_data.py's running counts behind the node frequency multiplier (order-dependent by design)."""

    def __init__(self):
        self.total = 0
        self.curv_0_1 = 0
        self.curv_0_2 = 0

    def multiplier(self, xy: np.ndarray) -> int:
        curvature, pl = trajectory_curvature(xy)
        self.total += 1
        if pl > 1.0:
            if curvature > 0.2:
                self.curv_0_2 += 1
                return 3 * int(np.floor(self.total / self.curv_0_2))
            if curvature > 0.1:
                self.curv_0_1 += 1
                return 3 * int(np.floor(self.total / self.curv_0_1))
        return 1


def vehicle_segments(scene: Scene, *, smoothing: str = "filter", smoothing_kwargs: dict | None = None):
    """Yield (instance, segment start, input xy (n,2), yaw (n,)) per contiguous finite-valid run >= 2."""
    for inst, track in scene.tracks.items():
        if not is_target_vehicle(track.category):
            continue
        finite = np.asarray(track.valid, bool) & np.isfinite(track.xy).all(1)
        xy = input_positions(track.xy, finite, scene.dt, smoothing, **(smoothing_kwargs or {}))
        segs = [(a, b) for a, b in valid_segments(finite) if b - a >= 2]
        for a, b in segs:
            yield inst, a, len(segs), xy[a:b], np.asarray(track.heading, np.float64)[a:b]


def scene_arrays(
    scene: Scene,
    *,
    smoothing: str = "filter",
    smoothing_kwargs: dict | None = None,
    counter: CurvatureCounter | None = None,
    hold_stationary: bool = False,
) -> SceneArrays:
    """Plain-array version of the Trajectron++ scene (see the module docstring)."""
    if abs(scene.dt - DT) > 1e-6:
        raise ValueError(f"scene {scene.name}: Trajectron++ conversion expects dt={DT} s, got {scene.dt}")
    segs = list(vehicle_segments(scene, smoothing=smoothing, smoothing_kwargs=smoothing_kwargs))
    if segs:
        first = min(a for _i, a, _n, _xy, _yaw in segs)
        start = np.stack([xy[0] for _i, a, _n, xy, _yaw in segs if a == first])  # (n, 2) at that keyframe
        offset = np.round(start.min(axis=0) - 50.0)
    else:
        offset = np.zeros(2)
    out = SceneArrays(scene.name, scene.num_steps, scene.dt, offset)
    for inst, a, nseg, xy, yaw in segs:
        mult = counter.multiplier(xy) if counter is not None else 1
        data = vehicle_state(xy - offset, yaw, scene.dt, hold_stationary=hold_stationary)
        node_id = inst if nseg == 1 else f"{inst}#{a}"
        out.nodes.append(NodeArrays(node_id, inst, int(a), data, mult))
    return out


def sample_keys(scene: Scene, history_steps: int = 4, future_steps: int = 12) -> list[tuple[str, int]]:
    """(instance, keyframe t) of every vehicle with history_steps past and future_steps future keyframes
    valid, the same candidate windows as `mtpp.data.samples.process_scene` (before its lane filters)."""
    need = history_steps + 1 + future_steps
    keys = []
    for inst, track in scene.tracks.items():
        if not is_target_vehicle(track.category):
            continue
        finite = np.asarray(track.valid, bool) & np.isfinite(track.xy).all(1)
        if len(finite) < need:
            continue
        window = np.convolve(finite.astype(int), np.ones(need, int), "valid") == need
        keys += [(inst, int(t)) for t in np.flatnonzero(window) + history_steps]
    return keys


# ----------------------------------------------------------------------------- Trajectron++ objects


def _rotate(xy: np.ndarray, alpha: float) -> np.ndarray:
    c, s = np.cos(alpha), np.sin(alpha)
    return xy @ np.array([[c, s], [-s, c]])  # CCW by alpha, row vectors


def _make_node(tt, node_type, na: NodeArrays, data: np.ndarray | None = None, non_aug_node=None):
    node = tt.Node(
        node_type=node_type,
        node_id=na.node_id,
        data=tt.DoubleHeaderNumpyArray(na.data if data is None else data, list(VEHICLE_COLUMNS)),
        first_timestep=na.first_timestep,
        frequency_multiplier=na.frequency_multiplier,
        non_aug_node=non_aug_node,
    )
    node.instance = na.instance
    return node


def pick_augmented(scene):
    """aug_func of training scenes: a random rotated copy (experiments/nuScenes/augment_function.py)."""
    scene_aug = scene.augmented[np.random.randint(len(scene.augmented))]
    scene_aug.temporal_scene_graph = scene.temporal_scene_graph
    scene_aug.map = scene.map
    return scene_aug


def to_trajectron_scene(tt, env, sa: SceneArrays, *, augment: bool = False, scene_map=None):
    """A Trajectron++ `Scene` from `SceneArrays`; with augment, also its 24 rotated copies (15° steps),
    each node's state recomputed from the rotated positions/yaw as process_data.py's augment_scene. `scene_map`
    (a `GeometricMap` in the scene's local frame) becomes `scene.map['VEHICLE']`, shared by the rotated copies: the
    package crops it around the unrotated node, as the official augmentation does."""
    vt = env.NodeType.VEHICLE
    scene = tt.Scene(timesteps=sa.num_steps, dt=sa.dt, name=sa.name, aug_func=pick_augmented if augment else None)
    scene.offset = sa.offset
    scene.map = None if scene_map is None else {"VEHICLE": scene_map}
    scene.nodes = [_make_node(tt, vt, na) for na in sa.nodes]
    if augment:
        scene.augmented = []
        for angle in AUGMENT_ANGLES_DEG:
            alpha = np.deg2rad(angle)
            aug = tt.Scene(timesteps=sa.num_steps, dt=sa.dt, name=sa.name, map=scene.map, non_aug_scene=scene)
            for na, node in zip(sa.nodes, scene.nodes):
                xy = _rotate(na.data[:, :2], alpha)
                yaw = wrap_angle(na.data[:, 8] + alpha)
                data = vehicle_state(xy, yaw, sa.dt, hold_stationary=False)
                aug.nodes.append(_make_node(tt, vt, na, data, non_aug_node=node))
            scene.augmented.append(aug)
    return scene


def make_environment(tt, scenes: list | None = None):
    """An `Environment` of VEHICLE nodes with process_data.py's standardization and attention radius."""
    env = tt.Environment(node_type_list=["VEHICLE"], standardization=standardization())
    env.attention_radius = {(env.NodeType.VEHICLE, env.NodeType.VEHICLE): ATTENTION_RADIUS_VEHICLE}
    env.robot_type = env.NodeType.VEHICLE
    env.scenes = scenes or []
    return env


def to_environment(tt, arrays: list[SceneArrays], hyperparams: dict, *, augment: bool = False, maps=None):
    """Environment over the given scenes, with offline temporal scene graphs (offline_scene_graph 'yes');
    `maps`: one `GeometricMap` per scene (int_ee_me), or None."""
    env = make_environment(tt)
    maps = maps if maps is not None else [None] * len(arrays)
    env.scenes = [to_trajectron_scene(tt, env, sa, augment=augment, scene_map=m) for sa, m in zip(arrays, maps)]
    for s in env.scenes:
        s.calculate_scene_graph(
            env.attention_radius, hyperparams["edge_addition_filter"], hyperparams["edge_removal_filter"]
        )
    return env
