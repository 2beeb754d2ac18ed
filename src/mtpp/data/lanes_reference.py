"""The slow reference of the paper's lane selection: `select_lanes` loops over lanes in Python and is the
definition of the result.

Tests and benchmarks compare the vectorised `mtpp.data.lane_index.LaneIndex` (what production runs) against it:
it must return identical selections on `LaneIndex.resampled`. Production never runs this module. The rules and
the choices where the paper is ambiguous are listed in `mtpp.data.lane_geometry`, whose helpers both use.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np

from mtpp.data.lane_geometry import (
    EXTENSION_FAILED,
    LANE_SPACING_M,
    MAX_EXTENSION_STEPS,
    NO_LANE_IN_DIRECTION,
    OFF_LANE,
    REAR_TOL_M,
    STATIONARY_EPS_M,
    Extension,
    LaneRegion,
    LaneSelection,
    OnLane,
    UnextendableSide,
    ahead_of,
    arc_length,
    as_line,
    build_selection,
    check_args,
    cos_between,
    cos_limit,
    dedupe_consecutive,
    direction_ok,
    join_skip,
    join_turn_ok,
    point_dist2,
    resample_polyline,
    segment_dist2,
    side_cross,
    stitch_reach,
    virtual_point,
)
from mtpp.errors import ConfigError


def _lane_direction(line: np.ndarray, j: int) -> tuple[float, float]:
    """L_j = l_j - l_{j-1}, with L_1 := L_2."""
    j = max(j, 1)
    return line[j, 0] - line[j - 1, 0], line[j, 1] - line[j - 1, 1]


def _geometric_candidates(lanes: dict[str, np.ndarray], last: np.ndarray, spacing: float, max_join: float) -> list[str]:
    """Lanes that may follow the polyline `last` by the paper's geometric rule, best first."""
    lx, ly = _lane_direction(last, len(last) - 1)
    vx, vy, norm = virtual_point(last[-1, 0], last[-1, 1], lx, ly, spacing)
    found = []
    for lane_id, line in lanes.items():
        d2 = point_dist2(line[:, 0], line[:, 1], vx, vy).min()
        if d2 <= max_join * max_join:
            found.append((d2, lane_id))
    out = []
    for _, lane_id in sorted(found):
        line = lanes[lane_id]
        rear = ahead_of(line[:, 0], line[:, 1], vx, vy, lx, ly, norm) < -REAR_TOL_M
        if np.count_nonzero(rear) < 2:
            out.append(lane_id)
    return out


def _graph_candidates(
    lanes: dict[str, np.ndarray], lane_id: str, successors: Mapping[str, Sequence[str]] | None
) -> list[str]:
    """Usable successors of lane_id, the least deviating from its last direction first (ties by id)."""
    lx, ly = _lane_direction(lanes[lane_id], len(lanes[lane_id]) - 1)
    keys = []
    for nxt in sorted(set((successors or {}).get(lane_id, ()))):
        if nxt in lanes:
            fx, fy = _lane_direction(lanes[nxt], 0)
            keys.append((-cos_between(lx, ly, fx, fy), nxt))
    return [nxt for _, nxt in sorted(keys)]


def next_candidates(
    lanes: dict[str, np.ndarray],
    lane_id: str,
    extension: str,
    successors: Mapping[str, Sequence[str]] | None,
    spacing: float,
    max_join: float,
    backtrack: bool,
    join_cos: float = -2.0,
) -> list[str]:
    """Every lane that may follow lane_id, best first (stitched ones are skipped by the caller); with a
    join angle (`join_cos` > -1) only those whose join turns by at most that angle (`join_turn_ok`)."""
    if extension == "graph":
        out = _graph_candidates(lanes, lane_id, successors)
    else:
        out = _geometric_candidates(lanes, lanes[lane_id], spacing, max_join)
        if backtrack:
            out += [c for c in _graph_candidates(lanes, lane_id, successors) if c not in out]
    last = lanes[lane_id]
    lx, ly = _lane_direction(last, len(last) - 1)
    return [c for c in out if join_turn_ok(lx, ly, last[-1, 0], last[-1, 1], lanes[c], join_cos)]


def _extend(
    lanes: dict[str, np.ndarray],
    lane_id: str,
    start: int,
    n_points: int,
    spacing: float,
    extension: str,
    successors: Mapping[str, Sequence[str]] | None,
    max_join: float,
    backtrack: bool = False,
    join_cos: float = -2.0,
) -> tuple[np.ndarray, tuple[str, ...]] | None:
    """Lane lane_id from its point start on, stitched with following lanes until the polyline is long
    enough, resampled to n_points exactly spacing apart along it; (points (n, 2), ids) or None.
    Without `backtrack` the first candidate not yet stitched is final; with it, depth first."""
    reach = stitch_reach(n_points, spacing)
    budget = [MAX_EXTENSION_STEPS]

    def grow(pieces: list[np.ndarray], ids: list[str]) -> tuple[np.ndarray, tuple[str, ...]] | None:
        if arc_length(np.concatenate(pieces))[-1] >= reach:
            return resample_polyline(np.concatenate(pieces), spacing, n_points), tuple(ids)
        cands = [
            c
            for c in next_candidates(lanes, ids[-1], extension, successors, spacing, max_join, backtrack, join_cos)
            if c not in ids
        ]
        last = lanes[ids[-1]]
        for nxt in cands if backtrack else cands[:1]:
            if backtrack:
                if budget[0] <= 0:
                    return None
                budget[0] -= 1
            cand = lanes[nxt]
            found = grow(pieces + [cand[join_skip(cand, last[-1, 0], last[-1, 1]) :]], ids + [nxt])
            if found is not None:
                return found
        return None

    return grow([lanes[lane_id][start:]], [lane_id])


def select_lanes_with_reason(
    position: np.ndarray,
    direction: np.ndarray,
    centerlines: Mapping[str, np.ndarray],
    max_angle_deg: float = 30.0,
    points_ahead: int = 17,
    spacing: float = LANE_SPACING_M,
    on_lane_distance: float = 2.0,
    *,
    extension: Extension = "geometric",
    successors: Mapping[str, Sequence[str]] | None = None,
    radius: float = 50.0,
    max_join_distance: float = 10.0,
    min_side_offset: float = 0.0,
    on_lane: OnLane = "centreline",
    region: LaneRegion | None = None,
    moving: bool = False,
    moving_lane_distance: float = 0.0,
    backtrack: bool = False,
    unextendable_side: UnextendableSide = "drop",
    max_join_angle_deg: float = 180.0,
) -> tuple[LaneSelection | None, str | None]:
    """Select the agent's three lanes; returns (selection, None) or (None, reason it was dropped).

    position, direction: (2,) agent position p_t and direction X_t = p_t - p_{t-1}, metres.
    centerlines: id -> (N, 2) centre points, `spacing` apart, in travel order (see resample_lanes).
    region: the map's `LaneRegion` (needed for on_lane="region"); moving: whether the agent moves, judged
    by the caller from its past (widens the region test to moving_lane_distance).
    """
    check_args(
        max_angle_deg,
        points_ahead,
        spacing,
        on_lane_distance,
        extension,
        successors,
        radius,
        max_join_distance,
        on_lane,
        moving_lane_distance,
        unextendable_side,
        max_join_angle_deg,
    )
    if on_lane == "region" and region is None:
        raise ConfigError("on_lane='region' needs the map's LaneRegion (full-resolution centrelines, polygons)")
    px, py = float(position[0]), float(position[1])
    dx, dy = float(direction[0]), float(direction[1])
    lanes = {}
    for lane_id in sorted(centerlines):
        line = dedupe_consecutive(as_line(centerlines[lane_id], lane_id))
        if len(line) >= 2 and np.isfinite(line).all():  # = is_usable(line) once deduplicated
            lanes[lane_id] = line

    def near_line(line: np.ndarray) -> bool:
        ex, ey = line[1:, 0] - line[:-1, 0], line[1:, 1] - line[:-1, 1]
        d2 = segment_dist2(px, py, line[:-1, 0], line[:-1, 1], ex, ey, ex * ex + ey * ey)
        return bool(d2.min() <= on_lane_distance * on_lane_distance)

    if on_lane == "region":
        inside = region.contains(px, py, max(on_lane_distance, moving_lane_distance) if moving else on_lane_distance)
    else:
        inside = any(near_line(line) for line in lanes.values())
    if not inside:
        return None, OFF_LANE
    has_direction = math.sqrt(dx * dx + dy * dy) >= STATIONARY_EPS_M  # a stationary agent filters nothing
    cos_min = cos_limit(max_angle_deg)
    kept = []  # (d2 of l_a, lane id, index a)
    for lane_id, line in lanes.items():
        d2 = point_dist2(line[:, 0], line[:, 1], px, py)
        a = int(np.argmin(d2))
        if d2[a] <= radius * radius:
            lx, ly = _lane_direction(line, a)
            if not has_direction or direction_ok(dx, dy, lx, ly, cos_min):
                kept.append((d2[a], lane_id, a))
    if not kept:
        return None, NO_LANE_IN_DIRECTION
    _, mid_id, mid_a = min(kept)
    mline = lanes[mid_id]
    mlx, mly = _lane_direction(mline, mid_a)
    mnorm = np.sqrt(mlx * mlx + mly * mly)
    best: dict[bool, tuple] = {}  # is_left -> (perpendicular distance, lane id, a)
    for _, lane_id, a in kept:
        if lane_id != mid_id:
            cross = side_cross(mlx, mly, mline[mid_a, 0], mline[mid_a, 1], lanes[lane_id][a, 0], lanes[lane_id][a, 1])
            dist = abs(cross) / mnorm
            key, left = (dist, lane_id, a), bool(cross > 0)
            if not dist < min_side_offset and (left not in best or key < best[left]):
                best[left] = key
    chosen = [best.get(True), (0.0, mid_id, mid_a), best.get(False)]
    slots = []
    for k, item in enumerate(chosen):
        if item is None:
            slots.append(None)
            continue
        ext = _extend(
            lanes,
            item[1],
            item[2],
            points_ahead + 1,
            spacing,
            extension,
            successors,
            max_join_distance,
            backtrack,
            cos_limit(max_join_angle_deg),
        )
        if ext is None and k != 1 and unextendable_side == "mask":
            slots.append(None)
            continue
        if ext is None:
            return None, EXTENSION_FAILED
        slots.append((ext[0], ext[1], lanes[item[1]][item[2]]))
    return build_selection(slots, points_ahead + 1), None


def select_lanes(
    position: np.ndarray,
    direction: np.ndarray,
    centerlines: Mapping[str, np.ndarray],
    max_angle_deg: float = 30.0,
    points_ahead: int = 17,
    spacing: float = LANE_SPACING_M,
    on_lane_distance: float = 2.0,
    *,
    extension: Extension = "geometric",
    successors: Mapping[str, Sequence[str]] | None = None,
    radius: float = 50.0,
    max_join_distance: float = 10.0,
    min_side_offset: float = 0.0,
    **rules,
) -> LaneSelection | None:
    """`select_lanes_with_reason` without the reason: None when the agent is dropped."""
    return select_lanes_with_reason(
        position,
        direction,
        centerlines,
        max_angle_deg,
        points_ahead,
        spacing,
        on_lane_distance,
        extension=extension,
        successors=successors,
        radius=radius,
        max_join_distance=max_join_distance,
        min_side_offset=min_side_offset,
        **rules,
    )[0]
