"""The paper's lane processing, shared part: element-wise geometry, resampling, the lane region, argument checks.

Production selects lanes with `mtpp.data.lane_index.LaneIndex` (vectorised); `mtpp.data.lanes_reference`
is the slow pure-Python definition tests and benchmarks compare it against. Both use the element-wise helpers
below, so every comparison sees bit-identical floats.
The keyword defaults of both are the paper-literal rules; the pipeline's defaults (`ProcessConfig`:
on_lane="region", backtrack, unextendable_side="mask") keep moving vehicles near junctions (README).

Choices where the paper is ambiguous (each one has a test in tests/unit/test_lanes.py):
- Centre points are resampled at 0, 5, 10, ... m along the line; no partial step is added at the end, a
  line shorter than 5 m keeps its start and end. Lanes with < 2 distinct finite points are skipped.
- Consecutive duplicate points are removed first, so every lane direction is non-zero.
- "In the lane region", `on_lane="centreline"` (the earlier, literal proxy): within `on_lane_distance` (2 m)
  of some resampled centreline polyline, measured to the segments, not the points; otherwise the agent is
  dropped ("off_lane"). `on_lane="region"` (`LaneRegion`): inside some lane or lane-connector polygon
  where the map has them, or within `on_lane_distance` of some full-resolution centreline, or, for an agent
  the caller marks as `moving` (from its past only), within `moving_lane_distance` of one. The 5 m chords of
  a curved connector cut its corner by up to 2 m, so the resampled test drops cars driving on it.
- Surrounding lanes: any centre point within `radius` (50 m) of the agent.
- Direction filter: the angle between X_t and L_j (L_1 := L_2) may be at most `max_angle_deg`,
  inclusive (cosine compared with 1e-12 slack). A stationary agent (|X_t| < 1e-6 m) filters nothing.
- Nearest-point and middle-lane ties go to the first point / the smallest lane id.
- Side of a lane: sign of cross(L_middle, l_a - l_middle); > 0 is left (CCW), == 0 (on the line) is
  right. Per side, the smallest perpendicular distance of l_a to the line wins, ties by lane id.
  `min_side_offset` (default 0 = the paper) excludes lanes whose l_a lies closer than that to the
  line; with chunked maps the middle lane's own successor/predecessor chunk lies on that line and,
  by the paper's rule, wins a side (see the module test), so 1-2 m is a sensible non-default.
- Output points (`points`) are exactly `spacing` apart along the stitched polyline: the chosen lane's
  resampled points from l_a on, then those of each stitched lane (a join between chunks, or the gap of a
  missing connector, is a straight segment of that polyline), resampled at 0, spacing, ...,
  points_ahead * spacing m of arc length from l_a (`resample_polyline`). Lanes are stitched until the
  polyline is that long, so a chunk's dropped partial step no longer shortens a step at the join.
  Direction filter, nearest point, sides and the extension's candidates use the per-lane points.
  (Tests: tests/unit/test_lane_spacing.py.)
- Extension ("geometric", the paper): v = l_k + spacing * L_k / |L_k|, L_k the last direction of the
  last stitched lane. Candidates are all usable lanes not yet stitched into this input with a centre
  point within `max_join_distance` (10 m) of v, ordered by that distance (ties by id). A candidate with
  >= 2 centre points in the rear half-plane (more than 1e-6 m behind the line through v orthogonal to
  L_k) is discarded. Points are taken from the candidate's first one on, except that a first point
  within 1e-6 m of the last stitched point (a shared chunk endpoint) is skipped, not duplicated.
- Extension ("graph", for comparison): follow `successors` of the last stitched lane, taking the one
  whose first direction deviates least from L_k (ties by id); no distance or rear test, so it jumps
  no gap but also never leaves the lane graph. No usable successor: "extension_failed".
- `backtrack=True`: a candidate whose own continuation cannot reach the length is discarded too, and the
  next one is tried (depth first, in the order above; with "geometric" the last lane's graph successors
  follow its geometric candidates), at most `MAX_EXTENSION_STEPS` candidate tries per lane input. Without
  it (the paper) the first candidate is final, so a straight-on lane that ends at the map's edge drops a car
  that turns onto a lane which does continue.
- `max_join_angle_deg` (180 = the paper: no test; the pipeline uses 90): a candidate (geometric or graph)
  is discarded if stitching it turns the polyline by more than that at a corner of the join (the last
  direction L_k -> the join segment -> the candidate's first segment; `join_turn_ok`). The geometric rule
  alone accepts a lane that starts ahead of v and runs back towards it (every point is ahead), which
  folds the lane input back on itself: 17 % of the shared real scenes' samples had such a lane.
- If the middle lane cannot be extended, the agent is dropped ("extension_failed"); a side lane that
  cannot be extended drops it too with `unextendable_side="drop"` (the paper), or is padded and masked
  with "mask" (the lane mask exists for missing side lanes).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Final, Literal

import numpy as np
import shapely

from mtpp.errors import ConfigError, DataError
from mtpp.rules import Rule, check_table, integer, number, one_of, positive

LANE_SPACING_M: Final[float] = 5.0  # m between centre points, as in the paper
OFF_LANE: Final[str] = "off_lane"
NO_LANE_IN_DIRECTION: Final[str] = "no_lane_in_direction"
EXTENSION_FAILED: Final[str] = "extension_failed"
STATIONARY_EPS_M: Final[float] = 1e-6  # |X_t| below this: no direction filtering
COS_TOL: Final[float] = 1e-12  # slack on the cosine so that exactly max_angle_deg is kept
REAR_TOL_M: Final[float] = 1e-6  # a point is "rear" only if more than this behind the line through v
JOIN_TOL_M: Final[float] = 1e-6  # a candidate's first point this close to l_k is a shared endpoint
_STEP_SLACK: Final[float] = 1e-9  # relative slack when counting full resampling steps

MAX_EXTENSION_STEPS: Final[int] = 64  # candidate lanes tried per lane input when backtracking

Extension = Literal["geometric", "graph"]
OnLane = Literal["centreline", "region"]
UnextendableSide = Literal["drop", "mask"]
Num = float | np.ndarray  # a scalar or an array of any shape; helpers work element-wise
LaneIds = tuple[tuple[str, ...] | None, tuple[str, ...] | None, tuple[str, ...] | None]


@dataclass(frozen=True, eq=False)
class LaneSelection:
    """The lane input of one agent: left, middle and right lane, each from its nearest point l_a on."""

    points: np.ndarray  # (3, P, 2) float64, P = points_ahead + 1; zeros where padded
    mask: np.ndarray  # (3,) bool, True where the lane exists; mask[1] (middle) is always True
    lane_ids: LaneIds  # per input: the lane ids stitched into it, in order; None where padded
    nearest: np.ndarray  # (3, 2) float64 nearest centre point l_a of each lane; zeros where padded


# ---- element-wise geometry shared with LaneIndex (same operations => bit-identical results) ----
def point_dist2(x: Num, y: Num, px: Num, py: Num) -> Num:
    """Squared distance of points (x, y) to (px, py)."""
    dx = x - px
    dy = y - py
    return dx * dx + dy * dy


def segment_dist2(px: Num, py: Num, ax: Num, ay: Num, ex: Num, ey: Num, len2: Num) -> Num:
    """Squared distance of (px, py) to segments a -> a + e with |e|^2 = len2 > 0."""
    t = np.clip(((px - ax) * ex + (py - ay) * ey) / len2, 0.0, 1.0)
    qx = ax + t * ex - px
    qy = ay + t * ey - py
    return qx * qx + qy * qy


def cos_limit(max_angle_deg: float) -> float:
    """Smallest cosine kept by the direction filter (inclusive at max_angle_deg)."""
    return math.cos(math.radians(max_angle_deg)) - COS_TOL


def direction_ok(dx: Num, dy: Num, lx: Num, ly: Num, cos_min: float) -> Num:
    """Whether the angle between agent direction (dx, dy) and lane directions (lx, ly) is small enough."""
    dot = dx * lx + dy * ly
    return dot >= cos_min * (np.sqrt(dx * dx + dy * dy) * np.sqrt(lx * lx + ly * ly))


def side_cross(lx: Num, ly: Num, mx: Num, my: Num, ax: Num, ay: Num) -> Num:
    """Cross product of line direction (lx, ly) at (mx, my) with points (ax, ay) - m; > 0 is left."""
    return lx * (ay - my) - ly * (ax - mx)


def virtual_point(kx: Num, ky: Num, lx: Num, ly: Num, spacing: float) -> tuple[Num, Num, Num]:
    """(vx, vy, |L_k|): l_k advanced by spacing along L_k."""
    norm = np.sqrt(lx * lx + ly * ly)
    return kx + spacing * (lx / norm), ky + spacing * (ly / norm), norm


def ahead_of(x: Num, y: Num, vx: Num, vy: Num, lx: Num, ly: Num, norm: Num) -> Num:
    """Signed distance of points ahead of the line through v orthogonal to L_k (< 0: rear)."""
    return ((x - vx) * lx + (y - vy) * ly) / norm


def cos_between(ax: Num, ay: Num, bx: Num, by: Num) -> Num:
    """Cosine of the angle between two non-zero directions."""
    return (ax * bx + ay * by) / (np.sqrt(ax * ax + ay * ay) * np.sqrt(bx * bx + by * by))


def join_skip(cand: np.ndarray, end_x: float, end_y: float) -> int:
    """1 if the candidate's first point is the last stitched point (a shared chunk endpoint, not repeated)."""
    return int(point_dist2(cand[0, 0], cand[0, 1], end_x, end_y) <= JOIN_TOL_M**2)


def join_turn_ok(lx: float, ly: float, end_x: float, end_y: float, cand: np.ndarray, join_cos: float) -> bool:
    """Whether stitching `cand` ((n, 2) centre points) after a polyline ending at (end_x, end_y) with last
    direction (lx, ly) turns by at most the join angle at each corner it makes: L_k -> the join segment
    (end -> first point taken) -> the candidate's first segment. A zero-length join is no corner."""
    if join_cos <= -1.0:  # 180 degrees: no test (the paper)
        return True
    pts = cand[join_skip(cand, end_x, end_y) :]
    dirs = [(lx, ly)]
    for (ax, ay), (bx, by) in zip([(end_x, end_y), *pts[:1]], pts[:2]):
        if point_dist2(bx, by, ax, ay) > JOIN_TOL_M**2:
            dirs.append((bx - ax, by - ay))
    return all(bool(direction_ok(a[0], a[1], b[0], b[1], join_cos)) for a, b in zip(dirs, dirs[1:]))


def arc_length(points: np.ndarray) -> np.ndarray:
    """(n, 2) polyline -> (n,) cumulative arc length from its first point, metres."""
    dx = points[1:, 0] - points[:-1, 0]  # (n-1,)
    dy = points[1:, 1] - points[:-1, 1]
    out = np.zeros(len(points))
    np.cumsum(np.sqrt(dx * dx + dy * dy), out=out[1:])
    return out


def stitch_reach(n_points: int, spacing: float) -> float:
    """Arc length a stitched polyline needs for n_points spacing apart (with rounding slack)."""
    return (n_points - 1) * spacing * (1.0 - _STEP_SLACK)


def resample_polyline(points: np.ndarray, spacing: float, n_points: int) -> np.ndarray:
    """(n, 2) polyline -> (n_points, 2) at arc length 0, spacing, 2 spacing, ... from its first point.

    The polyline must be at least stitch_reach(n_points, spacing) long; the slack is clamped to its end.
    """
    s = arc_length(points)  # (n,)
    t = np.arange(n_points) * spacing  # (n_points,)
    return np.stack([np.interp(t, s, points[:, 0]), np.interp(t, s, points[:, 1])], axis=1)


# ---- centrelines ----
def as_line(line: np.ndarray, lane_id: str = "?") -> np.ndarray:
    """A centreline as an (N, 2) float64 array; DataError naming the lane for another shape."""
    pts = np.asarray(line, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise DataError(f"lane {lane_id!r}: centreline must have shape (N, 2), got {pts.shape}")
    return pts


def dedupe_consecutive(line: np.ndarray) -> np.ndarray:
    """(N, 2) -> (M, 2) without consecutive duplicate points."""
    keep = np.ones(len(line), dtype=bool)
    keep[1:] = np.any(line[1:] != line[:-1], axis=1)
    return line[keep]


def is_usable(line: np.ndarray) -> bool:
    """A centreline needs finite coordinates and at least 2 distinct points."""
    pts = as_line(line)
    return len(pts) >= 2 and bool(np.isfinite(pts).all()) and bool(np.any(pts != pts[0]))


def resample_centerline(line: np.ndarray, spacing: float = LANE_SPACING_M) -> np.ndarray:
    """(N, 2) centreline -> (M, 2) points at 0, spacing, 2 spacing, ... m along it (M >= 2)."""
    pts = as_line(line)
    if not is_usable(pts):
        raise DataError("centreline has fewer than 2 distinct finite points; it cannot be resampled")
    geom = shapely.LineString(pts)
    steps = math.floor(geom.length / spacing + _STEP_SLACK)
    if steps == 0:
        return pts[[0, -1]].copy()
    points = shapely.line_interpolate_point(geom, np.arange(steps + 1) * spacing)
    return shapely.get_coordinates(points)


def resample_lanes(
    centerlines: Mapping[str, np.ndarray], spacing: float = LANE_SPACING_M
) -> tuple[dict[str, np.ndarray], tuple[str, ...]]:
    """Resample every usable lane (sorted by id); returns (id -> (M, 2), ids of the skipped lanes)."""
    out: dict[str, np.ndarray] = {}
    skipped: list[str] = []
    for lane_id in sorted(centerlines):
        line = as_line(centerlines[lane_id], lane_id)
        res = dedupe_consecutive(resample_centerline(line, spacing)) if is_usable(line) else line[:0]
        if len(res) >= 2:
            out[lane_id] = res
        else:
            skipped.append(lane_id)
    return out, tuple(skipped)


class LaneRegion:
    """The lane region of a map for the on-lane test (`on_lane="region"`): lane and lane-connector polygons
    where the map has them, and the centrelines at their full resolution (not resampled)."""

    def __init__(self, centerlines: Mapping[str, np.ndarray], polygons: Mapping[str, object] | None = None) -> None:
        lines = []
        for lane_id in sorted(centerlines):
            pts = dedupe_consecutive(as_line(centerlines[lane_id], lane_id))
            if len(pts) >= 2 and np.isfinite(pts).all():
                lines.append(shapely.LineString(pts))
        polys = [p for _, p in sorted((polygons or {}).items()) if p is not None and not shapely.is_empty(p)]
        self.num_polygons = len(polys)
        self._lines = shapely.STRtree(lines)
        self._polys = shapely.STRtree(polys)

    def contains(self, px: float, py: float, distance: float) -> bool:
        """Whether (px, py) lies in (or on the edge of) a lane polygon, or within `distance` m of a centreline."""
        pt = shapely.Point(px, py)
        if len(self._polys.query(pt, predicate="intersects")):
            return True
        return bool(len(self._lines.query(pt, predicate="dwithin", distance=distance)))


# The allowed values of the selection's arguments; ProcessConfig's fields of the same names (lane_radius: radius)
# take these rules, so data.process.* is checked by them too.
SELECT_RULES: Final[dict[str, Rule]] = {
    "max_join_angle_deg": positive(180),
    "on_lane": one_of("region", "centreline"),
    "unextendable_side": one_of("mask", "drop"),
    "moving_lane_distance": number(0),
    "max_angle_deg": number(0, 180),
    "points_ahead": integer(0),  # 0: one point per lane (the pipeline needs >= 1, see ProcessConfig)
    "spacing": positive(),
    "on_lane_distance": number(0),
    "radius": positive(),
    "max_join_distance": positive(),
    "extension": one_of("geometric", "graph"),
}


@functools.lru_cache(maxsize=64)
def _check_values(*values) -> None:
    """`SELECT_RULES` on `values` (in its order); each set of values is checked once (a select runs per agent),
    a refused one raises every time (lru_cache keeps no exceptions)."""
    check_table(SELECT_RULES, dict(zip(SELECT_RULES, values)), "")


def check_args(
    max_angle_deg: float,
    points_ahead: int,
    spacing: float,
    on_lane_distance: float,
    extension: str,
    successors: Mapping | None,
    radius: float,
    max_join_distance: float,
    on_lane: str = "centreline",
    moving_lane_distance: float = 0.0,
    unextendable_side: str = "drop",
    max_join_angle_deg: float = 180.0,
) -> None:
    """Raise ConfigError for a parameter combination that cannot work (each value against `SELECT_RULES`)."""
    values = (max_join_angle_deg, on_lane, unextendable_side, moving_lane_distance, max_angle_deg, points_ahead)
    values += (spacing, on_lane_distance, radius, max_join_distance, extension)
    try:
        hash(values)
    except TypeError:  # an unhashable value (a list, say): checked, and refused, without the cache
        check_table(SELECT_RULES, dict(zip(SELECT_RULES, values)), "")
    _check_values(*values)
    if extension == "graph" and successors is None:
        raise ConfigError("extension='graph' needs the lane successors")


def build_selection(slots: Sequence, n_points: int) -> LaneSelection:
    """slots: 3 entries (left, middle, right), each None or (points (n, 2), ids, nearest (2,))."""
    points = np.zeros((3, n_points, 2))  # (3, P, 2)
    nearest = np.zeros((3, 2))  # (3, 2)
    for k, slot in enumerate(slots):
        if slot is not None:
            points[k], nearest[k] = slot[0], slot[2]
    mask = np.array([slot is not None for slot in slots])
    lane_ids = tuple(None if slot is None else tuple(slot[1]) for slot in slots)
    for arr in (points, nearest, mask):
        arr.setflags(write=False)
    return LaneSelection(points=points, mask=mask, lane_ids=lane_ids, nearest=nearest)
