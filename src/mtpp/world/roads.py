"""Road network of one synthetic town: a rotated street grid with curved corners, 4-way and T junctions,
entry/exit stubs, two-way roads with 1-2 lanes per direction, lanes cut into 20-60 m chunks, and turning
lane connectors (left, right, straight) inside the junctions.

Everything is built as arcline primitives (geometry.py), so what the vehicles drive is exactly what the
map expansion file describes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from mtpp.world.geometry import STRAIGHT_RADIUS, Prim, chain, connect, offset, path_length, reverse, sample

ARM_ANGLES = {"E": 0.0, "N": math.pi / 2, "W": math.pi, "S": -math.pi / 2}  # rad, in the grid frame
OPPOSITE = {"E": "W", "W": "E", "N": "S", "S": "N"}
PARKING_WIDTH = 2.8  # m, parking strip beyond the outer lane (drivable, no lane)
WALKWAY_WIDTH = 2.5  # m, sidewalk beyond the parking strip
LATERAL_ACCEL = 1.8  # m/s^2, comfortable lateral acceleration: speed limit sqrt(a * R) on arcs
MAX_SPEED = 20.0  # m/s (72 km/h), the cap of the curvature speed limit; drivers' own speeds are lower
SIM_STEP = 0.5  # m, spacing of the sampled path geometry used by the simulator


@dataclass
class Geom:
    """A sampled centre curve: uniform arc lengths s, poses (x, y, unwrapped yaw) and curvature."""

    prims: list[Prim]
    s: np.ndarray  # (N,) m
    poses: np.ndarray  # (N, 3) m, m, rad
    kappa: np.ndarray  # (N,) 1/m


@dataclass
class Path:
    """A drivable path of the simulator: one lane of a road direction, or one lane connector."""

    kind: str  # "lane" | "connector"
    geom: int  # index into Town.geoms
    d: float  # m, lateral offset from the geom curve (left positive); 0 for connectors
    length: float  # m along the geom curve
    vlim: float  # m/s, curvature speed limit
    road: int = -1
    direction: int = 0  # +1 along the road's reference, -1 against it
    k: int = 0  # lane index, 0 = next to the centre line
    n_lanes: int = 1
    start: tuple[int, str] | None = None  # (junction, arm) the lane starts at; None = town entry
    end: tuple[int, str] | None = None  # (junction, arm) the lane ends at; None = town exit
    chunks: list[tuple[float, float]] = field(default_factory=list)  # lane pieces [a, b] in m along geom
    outgoing: dict[str, int] = field(default_factory=dict)  # movement -> connector path id
    turn: str = ""  # connector movement: straight | left | right
    junction: int = -1
    dst: int = -1  # connector target lane path
    in_map: bool = True  # False: a connector left out of the map (missing label)

    def prims(self, town: Town) -> list[Prim]:
        """The path's own centreline as primitives (lane: offset of the road-direction curve)."""
        g = town.geoms[self.geom].prims
        return offset(g, self.d) if self.kind == "lane" else g


@dataclass
class Road:
    prims: list[Prim]  # reference line from end a to end b (the centre line between the two directions)
    n_lanes: int  # lanes per direction
    half_width: float  # m, centre line to the outer edge of the parking strip
    a: tuple[int, str]  # (junction, arm) at the start
    b: tuple[int, str] | None  # (junction, arm) at the end; None for an entry/exit stub
    geoms: dict[int, int] = field(default_factory=dict)  # direction -> geom index


@dataclass
class Junction:
    center: np.ndarray  # (2,) m
    setback: float  # m, centre to the arm ends (where lanes stop and connectors begin)
    arms: dict[str, float] = field(default_factory=dict)  # arm name -> world angle (rad)
    roads: dict[str, int] = field(default_factory=dict)  # arm name -> road index


@dataclass
class Town:
    map_name: str
    lane_width: float  # m
    junctions: list[Junction]
    roads: list[Road]
    geoms: list[Geom]
    paths: list[Path]

    def lanes(self) -> list[int]:
        return [i for i, p in enumerate(self.paths) if p.kind == "lane"]

    def connectors(self) -> list[int]:
        return [i for i, p in enumerate(self.paths) if p.kind == "connector"]


def _speed_limit(prims: list[Prim]) -> float:
    radii = [p.radius for p in prims if p.sign != 0]
    return min([MAX_SPEED] + [math.sqrt(LATERAL_ACCEL * r) for r in radii])


def _add_geom(town: Town, prims: list[Prim]) -> int:
    s, poses, kappa = sample(prims, SIM_STEP)
    town.geoms.append(Geom(prims, s, poses, kappa))
    return len(town.geoms) - 1


def _chunk_bounds(length: float, rng: np.random.Generator) -> list[tuple[float, float]]:
    n = max(1, math.ceil(length / 48.0))
    base = length / n
    cuts = [base * i + rng.uniform(-0.15, 0.15) * base for i in range(1, n)]
    edges = [0.0] + cuts + [length]
    return list(zip(edges[:-1], edges[1:]))


def build_town(
    map_name: str,
    canvas: tuple[float, float],
    rng: np.random.Generator,
    *,
    nx: int = 5,
    ny: int = 4,
    missing_connectors: float = 0.05,
    block: tuple[float, float] = (115.0, 165.0),
) -> Town:
    """A rotated nx x ny street grid placed inside the map canvas (W, H) in metres; blocks are `block` m long
    along x (a range), about 0.91 of that along y."""
    w = float(rng.uniform(3.3, 3.7))
    alpha = float(rng.uniform(-0.6, 0.6))
    e1 = np.array([math.cos(alpha), math.sin(alpha)])
    e2 = np.array([-math.sin(alpha), math.cos(alpha)])
    xs = np.concatenate([[0.0], np.cumsum(rng.uniform(block[0], block[1], nx - 1))])
    ys = np.concatenate([[0.0], np.cumsum(rng.uniform(block[0] * 105.0 / 115.0, block[1] * 150.0 / 165.0, ny - 1))])
    center = np.array(canvas) / 2 + rng.uniform(-60.0, 60.0, 2)
    origin = center - xs[-1] / 2 * e1 - ys[-1] / 2 * e2
    node = {(i, j): origin + xs[i] * e1 + ys[j] * e2 for i in range(nx) for j in range(ny)}

    ring = int(rng.choice([1, 2]))
    n_col = [ring] + [int(rng.choice([1, 2], p=[0.4, 0.6])) for _ in range(nx - 2)] + [ring]
    n_row = [ring] + [int(rng.choice([1, 2], p=[0.4, 0.6])) for _ in range(ny - 2)] + [ring]
    if max(n_col + n_row) == 1:
        n_row[1] = 2
    corners = {(0, 0), (nx - 1, 0), (0, ny - 1), (nx - 1, ny - 1)}
    step = {"E": (1, 0), "W": (-1, 0), "N": (0, 1), "S": (0, -1)}

    def lanes_on(ij: tuple[int, int], arm: str) -> int:
        return n_row[ij[1]] if arm in "EW" else n_col[ij[0]]

    def inside(ij: tuple[int, int]) -> bool:
        return 0 <= ij[0] < nx and 0 <= ij[1] < ny

    # junctions and their arms (grid neighbours + optional outward stubs on the boundary)
    jid: dict[tuple[int, int], int] = {}
    town = Town(map_name, w, [], [], [], [])
    stubs: list[tuple[tuple[int, int], str]] = []
    for ij in sorted(node):
        if ij in corners:
            continue
        arms = [a for a, (di, dj) in step.items() if inside((ij[0] + di, ij[1] + dj))]
        outward = [a for a in step if a not in arms]
        if outward and rng.random() < 0.65:
            arms.append(outward[0])
            stubs.append((ij, outward[0]))
        max_hw = max(lanes_on(ij, a) * w + PARKING_WIDTH for a in arms)
        jn = Junction(node[ij], max_hw + float(rng.uniform(4.0, 6.0)))
        jn.arms = {a: alpha + ARM_ANGLES[a] for a in arms}
        jid[ij] = len(town.junctions)
        town.junctions.append(jn)

    def arm_pose(ij: tuple[int, int], arm: str, inward: bool) -> tuple[float, float, float]:
        jn = town.junctions[jid[ij]]
        ang = jn.arms[arm]
        p = jn.center + jn.setback * np.array([math.cos(ang), math.sin(ang)])
        return float(p[0]), float(p[1]), ang + (math.pi if inward else 0.0)

    def add_road(
        prims: list[Prim], n: int, a: tuple[int, int], arm_a: str, b: tuple[int, int] | None, arm_b: str | None
    ) -> None:
        r = Road(prims, n, n * w + PARKING_WIDTH, (jid[a], arm_a), None if b is None else (jid[b], arm_b))
        town.junctions[jid[a]].roads[arm_a] = len(town.roads)
        if b is not None:
            town.junctions[jid[b]].roads[arm_b] = len(town.roads)
        town.roads.append(r)

    for ij in sorted(jid):  # straight streets between two junctions (east and north neighbours)
        for arm in ("E", "N"):
            nb = (ij[0] + step[arm][0], ij[1] + step[arm][1])
            if nb in jid:
                x0, y0, yaw0 = arm_pose(ij, arm, False)
                x1, y1, yaw1 = arm_pose(nb, OPPOSITE[arm], True)
                add_road(connect(x0, y0, yaw0, x1, y1, yaw1), lanes_on(ij, arm), ij, arm, nb, OPPOSITE[arm])
    for c in sorted(corners):  # curved roads around the corners
        nbs = [((c[0] + di, c[1] + dj), OPPOSITE[a]) for a, (di, dj) in step.items() if inside((c[0] + di, c[1] + dj))]
        (a, arm_a), (b, arm_b) = nbs
        x0, y0, yaw0 = arm_pose(a, arm_a, False)
        x1, y1, yaw1 = arm_pose(b, arm_b, True)
        prims = connect(x0, y0, yaw0, x1, y1, yaw1, max_tangent=float(rng.uniform(22.0, 32.0)))
        add_road(prims, ring, a, arm_a, b, arm_b)
    for ij, arm in stubs:  # entry/exit stubs leaving the town
        x0, y0, yaw0 = arm_pose(ij, arm, False)
        add_road(
            chain(x0, y0, yaw0, [(0, STRAIGHT_RADIUS, float(rng.uniform(100.0, 130.0)))]),
            lanes_on(ij, arm),
            ij,
            arm,
            None,
            None,
        )

    # lane paths: lanes on the right of each direction, k = 0 next to the centre line
    arm_in: dict[tuple[int, str], list[int]] = {}
    arm_out: dict[tuple[int, str], list[int]] = {}
    for ri, road in enumerate(town.roads):
        for direction in (1, -1):
            prims = road.prims if direction == 1 else reverse(road.prims)
            g = _add_geom(town, prims)
            road.geoms[direction] = g
            length = path_length(prims)
            chunks = _chunk_bounds(length, rng)
            start, end = (road.a, road.b) if direction == 1 else (road.b, road.a)
            for k in range(road.n_lanes):
                d = -(k + 0.5) * w
                p = Path(
                    "lane",
                    g,
                    d,
                    length,
                    _speed_limit(offset(prims, d)),
                    road=ri,
                    direction=direction,
                    k=k,
                    n_lanes=road.n_lanes,
                    start=start,
                    end=end,
                    chunks=chunks,
                )
                town.paths.append(p)
                if end is not None:
                    arm_in.setdefault(end, []).append(len(town.paths) - 1)
                if start is not None:
                    arm_out.setdefault(start, []).append(len(town.paths) - 1)

    # lane connectors: straight k -> k, left from lane 0, right from the outer lane
    for ji, jn in enumerate(town.junctions):
        for arm_i in jn.arms:
            ins = sorted(arm_in.get((ji, arm_i), []), key=lambda p: town.paths[p].k)
            for arm_j in jn.arms:
                outs = sorted(arm_out.get((ji, arm_j), []), key=lambda p: town.paths[p].k)
                if arm_j == arm_i or not ins or not outs:
                    continue
                h_in = jn.arms[arm_i] + math.pi
                cross = math.sin(jn.arms[arm_j] - h_in)
                turn = "straight" if arm_j == OPPOSITE[arm_i] else ("left" if cross > 0 else "right")
                if turn == "straight":
                    pairs = list(zip(ins, outs))
                elif turn == "left":
                    pairs = [(ins[0], outs[0])]
                else:
                    pairs = [(ins[-1], outs[-1])]
                for src, dst in pairs:
                    x0, y0, yaw0 = town.paths[src].prims(town)[-1].end()
                    first = town.paths[dst].prims(town)[0]
                    prims = connect(x0, y0, yaw0, first.x, first.y, first.yaw)
                    g = _add_geom(town, prims)
                    town.paths.append(
                        Path(
                            "connector",
                            g,
                            0.0,
                            path_length(prims),
                            _speed_limit(prims),
                            turn=turn,
                            junction=ji,
                            dst=dst,
                            in_map=bool(rng.random() >= missing_connectors),
                        )
                    )
                    town.paths[src].outgoing[turn] = len(town.paths) - 1
    return town
