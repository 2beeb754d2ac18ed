"""Traffic of one synthetic scene: vehicles drive routes through a town's lane graph with the IDM
car-following model, stop and go at signalised junctions, change lanes, enter and leave the town;
parked cars stand in the parking strips and pedestrians walk on the sidewalks.

The simulation runs at 0.1 s; the scene keeps the keyframes (every 0.5 s) of the agents within the
observation radius of a fixed ego point, each contiguous visible stretch as one agent.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from mtpp.world.roads import LATERAL_ACCEL, MAX_SPEED, PARKING_WIDTH, WALKWAY_WIDTH, Town

DT = 0.1  # s, simulation step
STEPS_PER_KEYFRAME = 5  # 0.5 s keyframes
ALL_RED = 3.0  # s, amber + all-red between signal phases
STOP_DECEL = 3.5  # m/s^2, a vehicle stops for a red light if it can within this deceleration
DRIFT_TAU = 4.0  # s, time constant of a driver's lateral wander
APPROACH_DECEL = 1.5  # m/s^2, comfortable slowing before a slower (curved) path
STILL_MPS = 0.2  # m/s, a box slower than this is standing (its annotation may stay fixed)
SIZES = {"vehicle.car": (1.9, 4.6, 1.6), "vehicle.truck": (2.5, 7.2, 3.0), "vehicle.bus.rigid": (2.9, 11.0, 3.3)}


@dataclass
class Agent:
    """One observed agent: keyframes first .. first + n - 1."""

    category: str
    size: tuple[float, float, float]  # (width, length, height) m
    first: int  # first keyframe index
    xy: np.ndarray  # (n, 2) m, with annotation noise
    yaw: np.ndarray  # (n,) rad
    speed: np.ndarray  # (n,) m/s, true speed
    parked: bool = False


@dataclass
class SceneSim:
    agents: list[Agent]
    ego: np.ndarray  # (K, 3) x, y, yaw of the ego at each keyframe (driving or standing)
    turns: int  # junction movements planned: left or right
    straights: int  # junction movements planned: straight


def _lerp_geom(town_arrays: dict, g: np.ndarray, s: np.ndarray, lat: np.ndarray) -> np.ndarray:
    """(N, 4) x, y, yaw, kappa at arc length s along geoms g, laterally offset by lat (left positive)."""
    off, n, h = town_arrays["off"][g], town_arrays["n"][g], town_arrays["h"][g]
    u = np.clip(s / h, 0.0, n - 1 - 1e-9)
    i0 = np.floor(u).astype(np.int64)
    f = u - i0
    a, b = off + i0, off + np.minimum(i0 + 1, n - 1)
    P = town_arrays["poses"]
    x, y, yaw = (P[a] * (1 - f[:, None]) + P[b] * f[:, None]).T
    kap = town_arrays["kappa"][a]
    return np.stack([x - lat * np.sin(yaw), y + lat * np.cos(yaw), yaw, kap], axis=1)


def pack_geoms(town: Town) -> dict:
    """The town's sampled curves concatenated into flat arrays for vectorised lookups."""
    sizes = np.array([len(g.s) for g in town.geoms])
    return {
        "off": np.concatenate([[0], np.cumsum(sizes)[:-1]]),
        "n": sizes,
        "h": np.array([g.s[-1] / (len(g.s) - 1) for g in town.geoms]),
        "poses": np.concatenate([g.poses for g in town.geoms]),
        "kappa": np.concatenate([g.kappa for g in town.geoms]),
    }


def _smooth(tau: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Quintic 0 -> 1 blend and its derivative."""
    return tau**3 * (10 - 15 * tau + 6 * tau**2), 30 * tau**2 * (1 - tau) ** 2


class _Fleet:
    """Vehicle state arrays with room to grow."""

    FIELDS = (
        "path",
        "s",
        "v",
        "v0",
        "len",
        "T",
        "amax",
        "b",
        "lat",
        "lc_from",
        "lc_to",
        "lc_s0",
        "lc_len",
        "lc_at",
        "lc_target",
        "nxt",
        "off",
        "drift",
    )

    def __init__(self, cap: int, K: int):
        self.n = 0
        self.alive = np.zeros(cap, bool)
        for f in self.FIELDS:
            setattr(self, f, np.zeros(cap))
        self.cat: list[str] = []
        self.plan: list[str] = []
        self.rec = np.full((cap, K, 4), np.nan)  # x, y, yaw, speed at each keyframe

    def add(self) -> int:
        if self.n == len(self.alive):
            grow = len(self.alive)
            self.alive = np.concatenate([self.alive, np.zeros(grow, bool)])
            for f in self.FIELDS:
                setattr(self, f, np.concatenate([getattr(self, f), np.zeros(grow)]))
            self.rec = np.concatenate([self.rec, np.full((grow,) + self.rec.shape[1:], np.nan)])
        self.n += 1
        return self.n - 1


@dataclass(frozen=True)
class Behaviour:
    """Driver and annotation parameters of a scene (the world generator's knobs; see generate_world)."""

    density: float = 9.0  # moving vehicles per km of lane at the start
    turn_ratio: float = 0.35  # planned turns per straight junction crossing
    lane_change_prob: float = 0.3  # a straight crossing is preceded by a lane change
    speed: tuple[float, float] = (7.0, 20.0)  # m/s, range of the drivers' desired speeds
    accel: tuple[float, float] = (0.8, 1.6)  # m/s^2, range of the drivers' largest (IDM) accelerations
    signalised: float = 0.4  # share of junctions with traffic signals (the others: no stopping)
    lateral_offset: float = 0.5  # m, std of a driver's constant offset from the lane centreline
    lateral_drift: float = 0.25  # m, std of a slow (Ornstein-Uhlenbeck, 4 s) wander around that offset
    corner_cut: float = 1.0  # m, largest shift towards the inside of a turn, at the connector's middle
    noise: float = 0.04  # m, largest per-keyframe annotation noise std of a moving box (each track: 20-100%)
    noise_bias: float = 0.1  # m, std of a track's constant box offset
    fixed_when_stopped: float = 0.6  # probability that a track's box stays fixed while it stands still
    stationary_noise: float = 0.012  # m, per-keyframe noise std of a standing box that is not fixed
    parked: float = 24.0  # mean number of parked cars per scene (fewer where the strips near the ego are full)
    parked_on_lane: float = 0.25  # share of them parked at the lane edge (1.5-2 m from the outer lane's centreline)
    pedestrians: float = 8.0  # mean number of pedestrians per scene
    ego_driving: float = 0.0  # share of scenes whose ego drives with the traffic (the others: it stands)
    arterial_green: float = 0.5  # share of a signal's green time given to the phase with more incoming lanes
    side_speed: float = 1.0  # drivers' desired speed on roads of one lane per direction, times their own
    # the speed limits of curves, sqrt(a * R), at the lateral acceleration drivers accept there, and their slowing
    # before one. The defaults are generator v2's; the round-2 calibration on the real scenes' fast band (curves 3.0,
    # turns 1.5, slowing 1.0, with blocks of 160-260 m: experiment=real_world_round2) brought the fast band's
    # braking and CV error closer to the real scenes', but a network pre-trained on it transferred worse to them
    curve_accel: float = LATERAL_ACCEL  # m/s^2, on the curves of the roads
    turn_accel: float = LATERAL_ACCEL  # m/s^2, in junction turns (left, right)
    approach_decel: float = APPROACH_DECEL  # m/s^2, the slowing before a curve or turn of lower speed limit


def simulate_scene(
    town: Town,
    rng: np.random.Generator,
    *,
    num_keyframes: int,
    behaviour: Behaviour = Behaviour(),
    warmup: float = 20.0,
    obs_radius: float = 90.0,
) -> SceneSim:
    """Simulate one scene on `town` with the driver and annotation parameters `behaviour`."""
    bh = behaviour
    density, turn_ratio, lane_change_prob = bh.density, bh.turn_ratio, bh.lane_change_prob
    G = pack_geoms(town)
    paths = town.paths
    P_len = np.array([p.length for p in paths])
    P_geom = np.array([p.geom for p in paths])
    P_vlim = np.array([p.vlim for p in paths])
    # the curvature limits sqrt(a * R), at the drivers' own a: turn_accel in junction turns, curve_accel elsewhere
    P_turn = np.array([p.kind == "connector" and p.turn in ("left", "right") for p in paths])
    accept = np.where(P_turn, bh.turn_accel, bh.curve_accel)
    P_vlim = np.where(P_vlim < MAX_SPEED, np.minimum(P_vlim * np.sqrt(accept / LATERAL_ACCEL), MAX_SPEED), P_vlim)
    P_lane = np.array([p.kind == "lane" for p in paths])
    P_dst = np.array([p.dst for p in paths])
    # desired-speed factor of a path: side_speed on roads of one lane per direction (a connector: its target's)
    P_vf = np.array(
        [
            bh.side_speed if paths[p.dst if p.kind == "connector" else i].n_lanes == 1 else 1.0
            for i, p in enumerate(paths)
        ]
    )
    P_cut = (
        np.array([{"left": 1.0, "right": -1.0}.get(p.turn, 0.0) if p.kind == "connector" else 0.0 for p in paths])
        * bh.corner_cut
    )  # m, shift to the inside at a turning connector's middle
    signal = rng.random(len(town.junctions)) < bh.signalised  # junctions with traffic signals
    P_lightJ = np.array(
        [p.end[0] if p.kind == "lane" and p.end is not None and signal[p.end[0]] else -1 for p in paths]
    )
    P_phase = np.array([int(p.end[1] in "NS") if P_lightJ[i] >= 0 else 0 for i, p in enumerate(paths)])
    sibs: dict[tuple[int, int], list[int]] = {}
    for i, p in enumerate(paths):
        if p.kind == "lane":
            sibs.setdefault((p.road, p.direction), []).append(i)
    nJ = len(town.junctions)
    cyc_g = rng.uniform(18.0, 30.0, (nJ, 2))
    if bh.arterial_green != 0.5:  # the phase with more incoming lanes (the arterial) gets this share of the green
        lanes_in = np.zeros((nJ, 2))
        np.add.at(lanes_in, (P_lightJ[P_lightJ >= 0], P_phase[P_lightJ >= 0]), 1.0)
        major = np.argmax(lanes_in, axis=1)
        split = np.where(lanes_in[:, 0] == lanes_in[:, 1], 0.5, bh.arterial_green)
        total = cyc_g.sum(1)
        cyc_g[np.arange(nJ), major] = total * split
        cyc_g[np.arange(nJ), 1 - major] = total * (1 - split)
    cyc_off = rng.uniform(0.0, 100.0, nJ)
    p_turn = turn_ratio / (1.0 + turn_ratio)
    counts = {"turn": 0, "straight": 0}
    K = num_keyframes
    fleet = _Fleet(256, K)

    def decide(i: int, p: int, s_now: float) -> None:
        path = paths[p]
        fleet.lat[i], fleet.lc_len[i], fleet.lc_at[i] = path.d, 0.0, np.inf
        if path.kind == "connector":
            fleet.plan[i], fleet.nxt[i] = "", path.dst
            return
        if path.end is None:
            fleet.plan[i], fleet.nxt[i] = "exit", -1
            return
        lanes = sibs[(path.road, path.direction)]
        moves = sorted({m for q in lanes for m in paths[q].outgoing})
        turns = [m for m in moves if m != "straight"]
        if "straight" in moves and turns:
            move = str(rng.choice(turns)) if rng.random() < p_turn else "straight"
        else:
            move = str(rng.choice(moves))
        counts["turn" if move != "straight" else "straight"] += 1
        fleet.plan[i] = move
        target = p
        if move not in path.outgoing:  # mandatory lane change to a lane that has this movement
            target = next(q for q in lanes if move in paths[q].outgoing)
        elif move == "straight" and len(lanes) > 1 and rng.random() < lane_change_prob:
            target = int(rng.choice([q for q in lanes if q != p]))
        if target != p and path.length - s_now > 45.0:
            fleet.lc_at[i] = rng.uniform(s_now + 3.0, max(s_now + 4.0, path.length - 40.0))
            fleet.lc_target[i] = target
        elif target != p:  # too late to change smoothly: keep the lane, take what it allows
            fleet.plan[i] = move = "straight" if "straight" in path.outgoing else next(iter(path.outgoing))
        fleet.nxt[i] = path.outgoing.get(move, -1)  # -1 until a mandatory lane change starts

    def own_lateral(A: np.ndarray, pa: np.ndarray, sa: np.ndarray) -> np.ndarray:
        """(len(A),) m of lateral offset that is the driver's, not the lane's."""
        u = np.clip(sa / np.maximum(P_len[pa], 1e-6), 0.0, 1.0)
        return fleet.off[A] + fleet.drift[A] + P_cut[pa] * np.sin(np.pi * u)

    def spawn(p: int, s: float, v: float) -> None:
        i = fleet.add()
        r = rng.random()
        cat = "vehicle.bus.rigid" if r < 0.02 else ("vehicle.truck" if r < 0.07 else "vehicle.car")
        fleet.cat.append(cat)
        fleet.plan.append("")
        fleet.alive[i] = True
        fleet.path[i], fleet.s[i] = p, s
        fleet.v0[i] = rng.uniform(*bh.speed) * (0.85 if cat != "vehicle.car" else 1.0)
        fleet.off[i], fleet.drift[i] = rng.normal(0.0, bh.lateral_offset), rng.normal(0.0, bh.lateral_drift)
        fleet.v[i] = min(v, fleet.v0[i], P_vlim[p])
        fleet.len[i] = SIZES[cat][1] + rng.uniform(-0.3, 0.3)
        fleet.T[i], fleet.amax[i], fleet.b[i] = rng.uniform(1.1, 1.8), rng.uniform(*bh.accel), rng.uniform(1.8, 2.8)
        decide(i, p, s)

    lane_ids = town.lanes()
    spacing = max(12.0, 1000.0 / density)
    for p in lane_ids:
        s = rng.uniform(0.0, spacing)
        while s < P_len[p] - 5.0:
            spawn(p, s, rng.uniform(4.0, 12.0))
            s += 10.0 + rng.exponential(spacing - 10.0)
    entries = [p for p in lane_ids if paths[p].start is None]
    rate = density / 1000.0 * 9.0  # veh/s per entry lane, the flow at `density` and ~9 m/s

    warm = int(round(warmup / DT))
    total = warm + (K - 1) * STEPS_PER_KEYFRAME + 1
    for m in range(total):
        t = (m - warm) * DT
        A = np.flatnonzero(fleet.alive[: fleet.n])
        pa = fleet.path[A].astype(np.int64)
        sa, va, la = fleet.s[A], fleet.v[A], fleet.len[A]
        order = np.lexsort((sa, pa))
        po = pa[order]
        same = po[1:] == po[:-1]
        lead = np.full(len(A), -1)
        lead[order[:-1][same]] = order[1:][same]
        first = np.full(len(paths), -1)
        starts = np.r_[True, po[1:] != po[:-1]] if len(po) else np.zeros(0, bool)
        first[po[starts]] = order[starts]
        gap = np.full(len(A), np.inf)
        vl = va.copy()
        has = lead >= 0
        gap[has] = sa[lead[has]] - sa[has] - la[lead[has]]
        vl[has] = va[lead[has]]
        nx = fleet.nxt[A].astype(np.int64)
        rest = P_len[pa] - sa
        for hop in (nx, np.where(nx >= 0, P_dst[np.maximum(nx, 0)], -1)):
            q = ~has & (hop >= 0)
            f = np.where(q, first[np.maximum(hop, 0)], -1)
            q &= f >= 0
            gap[q] = rest[q] + sa[f[q]] - la[f[q]]
            vl[q] = va[f[q]]
            has |= q
            rest = rest + np.where(hop >= 0, P_len[np.maximum(hop, 0)], 0.0)
        # signals: a red light is a standing obstacle at the lane end for those who can still stop
        tau = (t + cyc_off) % (cyc_g.sum(1) + 2 * ALL_RED)
        green = np.where(
            tau < cyc_g[:, 0], 0, np.where((tau >= cyc_g[:, 0] + ALL_RED) & (tau < cyc_g.sum(1) + ALL_RED), 1, -1)
        )
        lj = P_lightJ[pa]
        dist = P_len[pa] - sa
        red = (lj >= 0) & (green[np.maximum(lj, 0)] != P_phase[pa])
        red &= (dist - 0.5 * la > va**2 / (2 * STOP_DECEL)) | (va < 0.5)
        sg = dist - 0.5 * la - 0.5
        upd = red & (sg < gap)
        gap[upd], vl[upd] = sg[upd], 0.0
        # IDM with a desired speed capped by the path's and the next path's curvature limits
        v0e = np.minimum(fleet.v0[A] * P_vf[pa], P_vlim[pa])
        nlim = np.where(nx >= 0, P_vlim[np.maximum(nx, 0)], np.inf)
        v0e = np.maximum(np.minimum(v0e, np.sqrt(nlim**2 + 2 * bh.approach_decel * np.maximum(dist, 0))), 0.5)
        T, amax, b = fleet.T[A], fleet.amax[A], fleet.b[A]
        s_star = 2.0 + np.maximum(0.0, va * T + va * (va - vl) / (2 * np.sqrt(amax * b)))
        acc = amax * (1 - (va / v0e) ** 4 - (s_star / np.maximum(gap, 0.2)) ** 2)
        acc = np.clip(acc, -9.0, amax)
        vn = np.maximum(0.0, va + acc * DT)
        # lateral position: the lane's offset (and lane-change blend), the driver's own offset and wander,
        # and the cut towards the inside of a turning connector
        fleet.drift[A] += -fleet.drift[A] * DT / DRIFT_TAU + bh.lateral_drift * math.sqrt(
            2 * DT / DRIFT_TAU
        ) * rng.standard_normal(len(A))
        lat_a = fleet.lat[A] + own_lateral(A, pa, sa)
        geo = _lerp_geom(G, P_geom[pa], sa, lat_a)
        factor = np.where(P_lane[pa], np.maximum(1 - geo[:, 3] * lat_a, 0.3), 1.0)
        fleet.v[A] = vn
        fleet.s[A] = sa + 0.5 * (va + vn) * DT / factor
        # lane changes: start scheduled ones if the target lane is clear; lateral blend over distance
        for i in A[fleet.s[A] >= fleet.lc_at[A]]:
            tgt = int(fleet.lc_target[i])
            on_t = np.flatnonzero(fleet.alive[: fleet.n] & (fleet.path[: fleet.n] == tgt))
            if np.any(np.abs(fleet.s[on_t] - fleet.s[i]) < 10.0) and P_len[tgt] - fleet.s[i] > 45.0:
                fleet.lc_at[i] += 5.0
                continue
            fleet.path[i], fleet.lc_at[i] = tgt, np.inf
            fleet.lc_from[i], fleet.lc_to[i], fleet.lc_s0[i] = fleet.lat[i], paths[tgt].d, fleet.s[i]
            fleet.lc_len[i] = min(max(15.0, fleet.v[i] * rng.uniform(3.0, 5.0)), P_len[tgt] - fleet.s[i] - 8.0)
            fleet.nxt[i] = paths[tgt].outgoing.get(fleet.plan[i], -1)
        lc = A[fleet.lc_len[A] > 0]
        tau_lc = np.clip((fleet.s[lc] - fleet.lc_s0[lc]) / np.maximum(fleet.lc_len[lc], 1e-6), 0, 1)
        fleet.lat[lc] = fleet.lc_from[lc] + (fleet.lc_to[lc] - fleet.lc_from[lc]) * _smooth(tau_lc)[0]
        fleet.lc_len[lc[tau_lc >= 1]] = 0.0
        # path transitions, exits and entries
        for i in A[fleet.s[A] >= P_len[fleet.path[A].astype(np.int64)]]:
            while fleet.alive[i] and fleet.s[i] >= P_len[int(fleet.path[i])]:
                fleet.s[i] -= P_len[int(fleet.path[i])]
                nxt = int(fleet.nxt[i])
                if nxt < 0:
                    fleet.alive[i] = False
                else:
                    fleet.path[i] = nxt
                    decide(i, nxt, fleet.s[i])
        for p in entries:
            if rng.random() < rate * DT:
                on_p = np.flatnonzero(fleet.alive[: fleet.n] & (fleet.path[: fleet.n] == p))
                if len(on_p) == 0 or fleet.s[on_p].min() > 20.0:
                    spawn(p, 0.0, rng.uniform(7.0, 11.0))
        if m >= warm and (m - warm) % STEPS_PER_KEYFRAME == 0:
            k = (m - warm) // STEPS_PER_KEYFRAME
            A = np.flatnonzero(fleet.alive[: fleet.n])
            pa = fleet.path[A].astype(np.int64)
            pose = _lerp_geom(G, P_geom[pa], fleet.s[A], fleet.lat[A] + own_lateral(A, pa, fleet.s[A]))
            yaw = pose[:, 2].copy()
            lcm = fleet.lc_len[A] > 0
            if lcm.any():
                i = A[lcm]
                tau_lc = np.clip((fleet.s[i] - fleet.lc_s0[i]) / fleet.lc_len[i], 0, 1)
                yaw[lcm] += np.arctan((fleet.lc_to[i] - fleet.lc_from[i]) * _smooth(tau_lc)[1] / fleet.lc_len[i])
            fleet.rec[A, k] = np.stack([pose[:, 0], pose[:, 1], yaw, fleet.v[A]], axis=1)
    return _observe(town, G, rng, fleet, counts, K=K, bh=bh, obs_radius=obs_radius)


def _observe(
    town: Town,
    G: dict,
    rng: np.random.Generator,
    fleet: _Fleet,
    counts: dict,
    *,
    K: int,
    bh: Behaviour,
    obs_radius: float,
) -> SceneSim:
    """Agents seen from the ego, with annotation noise; adds parked cars and pedestrians.

    The ego drives in an `ego_driving` share of scenes: it is one of the simulated cars present at every keyframe
    (taken out of the annotations), so vehicles moving with it stay in view as they do in recorded data. Otherwise
    it stands at a junction (60 %) or in the middle of a road."""
    cars = [
        i for i in range(fleet.n) if fleet.cat[i] == "vehicle.car" and not np.isnan(fleet.rec[i, :, 0]).any()
    ]  # candidates for a driving ego: cars in the town for the whole scene
    drives = bh.ego_driving > 0 and bool(cars) and rng.random() < bh.ego_driving  # (no draw when off)
    ego_id = int(cars[int(rng.integers(len(cars)))]) if drives else -1
    if ego_id >= 0:
        ego = fleet.rec[ego_id, :, :3].copy()  # (K, 3) x, y, yaw
    else:
        if rng.random() < 0.6:
            focal = town.junctions[int(rng.integers(len(town.junctions)))].center + rng.uniform(-12, 12, 2)
        else:
            g = town.geoms[town.roads[int(rng.integers(len(town.roads)))].geoms[1]]
            focal = g.poses[len(g.s) // 2, :2] + rng.uniform(-5, 5, 2)
        ego = np.tile([focal[0], focal[1], float(rng.uniform(-math.pi, math.pi))], (K, 1))
    route = cKDTree(ego[:, :2])  # the ego's positions: what is near them is what it sees

    def seen(xy: np.ndarray) -> np.ndarray:
        """(K,) keyframe k's point xy[k] (K, 2) is within obs_radius of the ego at k."""
        return np.hypot(xy[:, 0] - ego[:, 0], xy[:, 1] - ego[:, 1]) <= obs_radius

    agents: list[Agent] = []

    def noisy(xy: np.ndarray, yaw: np.ndarray, speed: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Annotated boxes of one track: a constant offset, per-keyframe noise while moving, and while standing
        either a box that stays where it was (a `fixed_when_stopped` share of tracks) or small noise."""
        sigma = bh.noise * rng.uniform(0.2, 1.0)
        still = speed < STILL_MPS
        sig = np.where(still, bh.stationary_noise, sigma)[:, None]
        xy = xy + rng.normal(0.0, bh.noise_bias, 2) + rng.normal(0.0, 1.0, xy.shape) * sig
        yaw = yaw + rng.normal(0.0, 1.0, yaw.shape) * (0.01 + 0.05 * sig[:, 0])
        if rng.random() < bh.fixed_when_stopped:
            for k in range(1, len(xy)):  # a standing box keeps its previous annotation
                if still[k] and still[k - 1]:
                    xy[k], yaw[k] = xy[k - 1], yaw[k - 1]
        return xy, yaw

    for i in range(fleet.n):
        if i == ego_id:
            continue
        rec = fleet.rec[i]
        vis = ~np.isnan(rec[:, 0]) & seen(rec[:, :2])
        edges = np.flatnonzero(np.diff(np.r_[0, vis.astype(int), 0]))
        w, length, h = SIZES[fleet.cat[i]]
        size = (w + float(rng.uniform(-0.1, 0.1)), float(fleet.len[i]), h + float(rng.uniform(-0.1, 0.1)))
        for a, b in zip(edges[::2], edges[1::2]):
            xy, yaw = noisy(rec[a:b, :2], rec[a:b, 2], rec[a:b, 3])
            agents.append(Agent(fleet.cat[i], size, int(a), xy, yaw, rec[a:b, 3].copy()))

    # parked cars: in the parking strip on the right of a road direction, away from junctions and lanes
    lane_pts = np.concatenate(
        [
            town.geoms[p.geom].poses[:, :2]
            + p.d * np.stack([-np.sin(town.geoms[p.geom].poses[:, 2]), np.cos(town.geoms[p.geom].poses[:, 2])], axis=1)
            for p in town.paths
        ]
    )  # lane and connector centrelines
    lane_tree = cKDTree(lane_pts)
    # candidate spots: random points in the strips of long lanes near the ego, then taken in turn if 7 m apart
    long_lanes = [p for p in town.paths if p.kind == "lane" and p.length >= 60.0]
    n_cand = 400 + 40 * int(bh.parked)
    pick = rng.integers(len(long_lanes), size=n_cand)
    lane_len = np.array([p.length for p in long_lanes])[pick]
    s_c = rng.uniform(25.0, lane_len - 25.0)
    strip = np.array([-(p.n_lanes * town.lane_width + PARKING_WIDTH - 1.2) for p in long_lanes])[pick]
    outer = np.array([-(p.n_lanes - 0.5) * town.lane_width for p in long_lanes])[pick]  # outer lane centreline
    edge = rng.random(n_cand) < bh.parked_on_lane  # parked at the lane edge: 1.5-2 m from its centreline
    d_c = np.where(edge, outer - rng.uniform(1.5, 2.0, n_cand), strip)
    cand = _lerp_geom(G, np.array([p.geom for p in long_lanes])[pick], s_c, d_c)  # (n_cand, 4)
    ok = (route.query(cand[:, :2])[0] <= obs_radius * 0.9) & (
        lane_tree.query(cand[:, :2])[0] >= np.where(edge, 1.4, 3.0)
    )
    n_parked = int(rng.poisson(bh.parked))
    placed: list[np.ndarray] = []
    for x, y, yaw, _k in cand[ok]:
        if len(placed) >= n_parked:
            break
        xy = np.array([x, y])
        if placed and np.min(np.hypot(*(np.array(placed) - xy).T)) < 7.0:
            continue
        placed.append(xy)
        edges = np.flatnonzero(np.diff(np.r_[0, seen(np.tile(xy, (K, 1))).astype(int), 0]))  # (all K: standing ego)
        size = None  # drawn after the first stretch's noise (the draw order of generator-2 worlds)
        for a, b in zip(edges[::2], edges[1::2]):
            xyn, yawn = noisy(np.tile(xy, (b - a, 1)), np.full(b - a, yaw), np.zeros(b - a))
            size = size or (1.9, float(rng.uniform(4.2, 4.9)), 1.6)
            agents.append(Agent("vehicle.car", size, int(a), xyn, yawn, np.zeros(b - a), parked=True))

    # pedestrians: walk back and forth along a sidewalk
    kt = np.arange(K) * 0.5
    for _ in range(int(rng.poisson(bh.pedestrians))):
        for _try in range(30):  # start near the ego
            road = town.roads[int(rng.integers(len(town.roads)))]
            g = road.geoms[1]
            length = town.geoms[g].s[-1]
            s0 = rng.uniform(3.0, length - 3.0)
            if route.query(town.geoms[g].poses[int(s0 / G["h"][g]), :2])[0] < obs_radius * 0.8:
                break
        d = rng.choice([-1.0, 1.0]) * (road.half_width + WALKWAY_WIDTH / 2)
        speed = rng.uniform(1.0, 1.6) * rng.choice([-1.0, 1.0])
        span = length - 6.0
        u = (s0 - 3.0 + speed * kt) % (2 * span)
        s = 3.0 + np.where(u < span, u, 2 * span - u)
        pose = _lerp_geom(G, np.full(K, g), s, np.full(K, d))
        forward = (u < span) == (speed > 0)
        yaw = pose[:, 2] + np.where(forward, 0.0, math.pi)
        vis = seen(pose[:, :2])
        edges = np.flatnonzero(np.diff(np.r_[0, vis.astype(int), 0]))
        for a, b in zip(edges[::2], edges[1::2]):
            xy, yw = noisy(pose[a:b, :2], yaw[a:b], np.full(b - a, abs(speed)))
            agents.append(Agent("human.pedestrian.adult", (0.7, 0.7, 1.75), int(a), xy, yw, np.full(b - a, abs(speed))))
    return SceneSim(agents, ego, counts["turn"], counts["straight"])
