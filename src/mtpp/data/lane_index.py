"""Fast path for lane selection: a map's lanes resampled once into flat numpy arrays.

`LaneIndex.select` gives the same result as the slow reference `mtpp.data.lanes_reference.select_lanes_with_reason`
on `LaneIndex.resampled` (same lanes, bit-identical points, same reasons). Per agent it is vectorised over
the lanes whose bounding box reaches the agent; a lane's extension from a given start point depends
only on the map, so it is computed once (per parameter set) and memoised. The on-lane test of
`on_lane="region"` is the same `LaneRegion` object for both.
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
    build_selection,
    check_args,
    cos_between,
    cos_limit,
    direction_ok,
    join_skip,
    join_turn_ok,
    point_dist2,
    resample_lanes,
    resample_polyline,
    segment_dist2,
    side_cross,
    stitch_reach,
    virtual_point,
)

_BOX_SLACK_M = 1e-6  # widen bounding-box prefilters so that rounding never drops a lane


class LaneIndex:
    """All lanes of one map, resampled to `spacing`, as flat arrays for fast `select` calls."""

    def __init__(
        self,
        centerlines: Mapping[str, np.ndarray],
        successors: Mapping[str, Sequence[str]] | None = None,
        spacing: float = LANE_SPACING_M,
        polygons: Mapping[str, object] | None = None,
    ) -> None:
        self.spacing = float(spacing)
        self.resampled, self.skipped = resample_lanes(centerlines, self.spacing)  # sorted by id
        self._raw, self._polygons = centerlines, polygons
        self._region: LaneRegion | None = None
        self.successors = successors
        self.ids: tuple[str, ...] = tuple(self.resampled)
        self._index = {lane_id: i for i, lane_id in enumerate(self.ids)}
        lines = list(self.resampled.values()) or [np.zeros((0, 2))]
        self._count = np.array([len(line) for line in lines], dtype=np.int64)  # (L,)
        self._start = np.concatenate([[0], np.cumsum(self._count)[:-1]]).astype(np.int64)  # (L,)
        pts = np.concatenate(lines)  # (P, 2)
        self._xy = np.ascontiguousarray(pts)  # (P, 2), lanes' points are slices of it
        self._x, self._y = pts[:, 0].copy(), pts[:, 1].copy()  # (P,)
        self._dx, self._dy = np.zeros(len(pts)), np.zeros(len(pts))  # (P,) L_i = l_i - l_{i-1}
        self._dx[1:], self._dy[1:] = self._x[1:] - self._x[:-1], self._y[1:] - self._y[:-1]
        if len(self.ids):
            self._dx[self._start], self._dy[self._start] = self._dx[self._start + 1], self._dy[self._start + 1]
            box = [np.minimum.reduceat, np.maximum.reduceat]
            self._box = np.stack([f(c, self._start) for f in box for c in (self._x, self._y)])  # (4, L)
        else:
            self._box = np.zeros((4, 0))
        # segment i -> i+1 of a lane is stored at its first point i (the lane's last point has none)
        self._ex = np.append(self._x[1:] - self._x[:-1], 1.0)  # (P,)
        self._ey = np.append(self._y[1:] - self._y[:-1], 0.0)  # (P,)
        self._len2 = self._ex * self._ex + self._ey * self._ey  # (P,)
        self._next_cache: dict[tuple, list[int]] = {}
        self._ext_cache: dict[tuple, tuple[np.ndarray, tuple[str, ...]] | None] = {}

    def __len__(self) -> int:
        return len(self.ids)

    @property
    def region(self) -> LaneRegion:
        """The map's lane region (full-resolution centrelines and polygons), built on first use."""
        if self._region is None:
            self._region = LaneRegion(self._raw, self._polygons)
        return self._region

    # ---- vectorised building blocks ----
    def _near(self, px: float, py: float, reach: float) -> np.ndarray:
        """Indices of lanes whose bounding box comes within reach of (px, py), ascending (= by id)."""
        r = reach + _BOX_SLACK_M
        b = self._box
        return np.flatnonzero((b[0] - r <= px) & (px <= b[2] + r) & (b[1] - r <= py) & (py <= b[3] + r))

    def _gather(self, lanes: np.ndarray, drop_last: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """(point indices of these lanes, concatenated; offset of each lane in them (len(lanes)+1,))."""
        counts = self._count[lanes] - int(drop_last)
        offs = np.zeros(len(lanes) + 1, dtype=np.int64)
        np.cumsum(counts, out=offs[1:])
        return np.arange(offs[-1]) + np.repeat(self._start[lanes] - offs[:-1], counts), offs

    def _lane_minima(self, d2: np.ndarray, offs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per lane: (min of d2, position in d2 of its first minimum)."""
        lane_min = np.minimum.reduceat(d2, offs[:-1])
        hits = np.flatnonzero(d2 == np.repeat(lane_min, np.diff(offs)))
        lane_of = np.searchsorted(offs, hits, side="right") - 1
        first = hits[np.concatenate([[True], lane_of[1:] != lane_of[:-1]])]
        return lane_min, first

    # ---- extension, memoised per map ----
    def _graph_candidates(self, lane: int) -> list[int]:
        """Usable successors of `lane`, the least deviating from its last direction first (ties by id)."""
        end = self._start[lane] + self._count[lane] - 1
        succ = sorted({self._index[s] for s in (self.successors or {}).get(self.ids[lane], ()) if s in self._index})
        keys = []
        for s in succ:
            first = self._start[s] + 1
            keys.append((-cos_between(self._dx[end], self._dy[end], self._dx[first], self._dy[first]), s))
        return [s for _, s in sorted(keys)]

    def _next_candidates(
        self, lane: int, extension: str, max_join: float, backtrack: bool = False, join_cos: float = -2.0
    ) -> list[int]:
        """Lanes that may follow `lane`, best first, before excluding the ones already stitched."""
        key = (lane, extension, max_join, backtrack, join_cos)
        if key in self._next_cache:
            return self._next_cache[key]
        end = self._start[lane] + self._count[lane] - 1
        lx, ly = self._dx[end], self._dy[end]
        if extension == "geometric":
            vx, vy, norm = virtual_point(self._x[end], self._y[end], lx, ly, self.spacing)
            near = self._near(vx, vy, max_join)
            idx, offs = self._gather(near)
            x, y = self._x[idx], self._y[idx]
            lane_min = np.minimum.reduceat(point_dist2(x, y, vx, vy), offs[:-1]) if len(near) else near
            rear = ahead_of(x, y, vx, vy, lx, ly, norm) < -REAR_TOL_M
            n_rear = np.add.reduceat(rear.astype(np.int64), offs[:-1]) if len(near) else near
            order = np.lexsort((near, lane_min))
            ok = (lane_min <= max_join * max_join) & (n_rear < 2)
            result = [int(near[o]) for o in order if ok[o]]
            if backtrack:
                result += [c for c in self._graph_candidates(lane) if c not in result]
        else:
            result = self._graph_candidates(lane)
        ex, ey = self._x[end], self._y[end]
        lines = [self._xy[self._start[c] : self._start[c] + self._count[c]] for c in result]
        result = [c for c, line in zip(result, lines) if join_turn_ok(lx, ly, ex, ey, line, join_cos)]
        self._next_cache[key] = result
        return result

    def _extend(
        self,
        lane: int,
        a: int,
        n_points: int,
        extension: str,
        max_join: float,
        backtrack: bool = False,
        join_cos: float = -2.0,
    ) -> tuple[np.ndarray, tuple[str, ...]] | None:
        """Lane `lane` from its point a on, stitched until long enough and resampled to n_points exactly
        `spacing` apart along the polyline: ((n, 2), lane ids) or None; memoised. Without `backtrack` the
        first candidate not yet stitched is final; with it, depth first (as `lanes_reference._extend`)."""
        key = (lane, a, n_points, extension, max_join, backtrack, join_cos)
        if key in self._ext_cache:
            return self._ext_cache[key]
        reach = stitch_reach(n_points, self.spacing)
        budget = [MAX_EXTENSION_STEPS]

        def grow(pieces: list[np.ndarray], stitched: list[int]) -> tuple[np.ndarray, tuple[str, ...]] | None:
            line = np.concatenate(pieces)
            if arc_length(line)[-1] >= reach:
                return resample_polyline(line, self.spacing, n_points), tuple(self.ids[i] for i in stitched)
            cands = [
                c
                for c in self._next_candidates(stitched[-1], extension, max_join, backtrack, join_cos)
                if c not in stitched
            ]
            end = self._start[stitched[-1]] + self._count[stitched[-1]] - 1
            for nxt in cands if backtrack else cands[:1]:
                if backtrack:
                    if budget[0] <= 0:
                        return None
                    budget[0] -= 1
                cand = self._xy[self._start[nxt] : self._start[nxt] + self._count[nxt]]
                found = grow(pieces + [cand[join_skip(cand, self._x[end], self._y[end]) :]], stitched + [nxt])
                if found is not None:
                    return found
            return None

        s = self._start[lane]
        result = grow([self._xy[s + a : s + self._count[lane]]], [lane])
        self._ext_cache[key] = result
        return result

    # ---- the public call ----
    def select(
        self,
        position: np.ndarray,
        direction: np.ndarray,
        *,
        max_angle_deg: float = 30.0,
        points_ahead: int = 17,
        on_lane_distance: float = 2.0,
        extension: Extension = "geometric",
        radius: float = 50.0,
        max_join_distance: float = 10.0,
        min_side_offset: float = 0.0,
        on_lane: OnLane = "centreline",
        moving: bool = False,
        moving_lane_distance: float = 0.0,
        backtrack: bool = False,
        unextendable_side: UnextendableSide = "drop",
        max_join_angle_deg: float = 180.0,
    ) -> tuple[LaneSelection | None, str | None]:
        """Same as `select_lanes_with_reason(position, direction, self.resampled, ..., region=self.region)`."""
        check_args(
            max_angle_deg,
            points_ahead,
            self.spacing,
            on_lane_distance,
            extension,
            self.successors,
            radius,
            max_join_distance,
            on_lane,
            moving_lane_distance,
            unextendable_side,
            max_join_angle_deg,
        )
        px, py = float(position[0]), float(position[1])
        dx, dy = float(direction[0]), float(direction[1])
        if on_lane == "region":  # in a lane polygon, or near a full-resolution centreline
            reach = max(on_lane_distance, moving_lane_distance) if moving else on_lane_distance
            if not self.region.contains(px, py, reach):
                return None, OFF_LANE
        else:  # within on_lane_distance of some resampled segment
            near_on = self._near(px, py, on_lane_distance)
            seg, _ = self._gather(near_on, drop_last=True)
            d2seg = segment_dist2(px, py, self._x[seg], self._y[seg], self._ex[seg], self._ey[seg], self._len2[seg])
            if not len(seg) or d2seg.min() > on_lane_distance * on_lane_distance:
                return None, OFF_LANE
        # surrounding lanes, nearest point l_a of each, direction filter
        near = self._near(px, py, radius)
        if not len(near):
            return None, NO_LANE_IN_DIRECTION
        idx, offs = self._gather(near)
        lane_min, first = self._lane_minima(point_dist2(self._x[idx], self._y[idx], px, py), offs)
        pa = idx[first]  # (K,) global index of each lane's l_a
        keep = lane_min <= radius * radius
        if math.sqrt(dx * dx + dy * dy) >= STATIONARY_EPS_M:
            keep &= direction_ok(dx, dy, self._dx[pa], self._dy[pa], cos_limit(max_angle_deg))
        if not keep.any():
            return None, NO_LANE_IN_DIRECTION
        # middle lane, then the side of each other lane's l_a
        mid = int(np.argmin(np.where(keep, lane_min, np.inf)))
        m = pa[mid]
        mlx, mly = self._dx[m], self._dy[m]
        cross = side_cross(mlx, mly, self._x[m], self._y[m], self._x[pa], self._y[pa])
        dist = np.abs(cross) / np.sqrt(mlx * mlx + mly * mly)
        others = keep & ~(dist < min_side_offset)
        others[mid] = False
        chosen = []
        for side in (others & (cross > 0), None, others & ~(cross > 0)):
            if side is None:
                chosen.append(mid)
            elif side.any():
                chosen.append(int(np.argmin(np.where(side, dist, np.inf))))
            else:
                chosen.append(None)
        slots = []
        for slot, k in enumerate(chosen):
            if k is None:
                slots.append(None)
                continue
            lane = int(near[k])
            ext = self._extend(
                lane,
                int(pa[k] - self._start[lane]),
                points_ahead + 1,
                extension,
                float(max_join_distance),
                backtrack,
                cos_limit(max_join_angle_deg),
            )
            if ext is None and slot != 1 and unextendable_side == "mask":
                slots.append(None)
                continue
            if ext is None:
                return None, EXTENSION_FAILED
            slots.append((ext[0], ext[1], (self._x[pa[k]], self._y[pa[k]])))
        return build_selection(slots, points_ahead + 1), None
