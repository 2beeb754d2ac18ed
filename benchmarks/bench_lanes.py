"""Benchmark lane selection: the per-agent reference `select_lanes` vs `LaneIndex.select`, on a synthetic
grid city of a few hundred chunked lanes; checks that both give identical selections and drop reasons.
The agents are taken in chunks, and each chunk is timed with every method in turn (the order reversed every
other chunk, benchmarks/_timing.py), so load from other jobs hits all alike: "cold" is a fresh index meeting
each chunk for the first time, "warm" an index that has seen every agent once. Rates are totals over the
chunks; each method prints one RATIO line (per-chunk speed-ups: median and p10-p90).

    python benchmarks/bench_lanes.py [--blocks 3] [--agents 1000] [--chunks 10] [--extension geometric graph]

`make_grid_map` and `random_agents` are also used by tests/unit/test_lanes.py.
"""

from __future__ import annotations

import argparse
import time
from collections import Counter

import numpy as np

from mtpp.data.lane_geometry import LaneSelection
from mtpp.data.lane_index import LaneIndex
from mtpp.data.lanes_reference import select_lanes_with_reason

_LEFT = np.array([[0.0, -1.0], [1.0, 0.0]])  # rotates a direction 90 degrees CCW


def _polyline(points: np.ndarray, density: float) -> np.ndarray:
    """Densify a polyline (K, 2) -> (N, 2) with points about `density` metres apart."""
    out = [points[:1]]
    for a, b in zip(points[:-1], points[1:]):
        n = max(1, int(np.ceil(np.linalg.norm(b - a) / density)))
        out.append(a + (b - a) * (np.arange(1, n + 1) / n)[:, None])
    return np.concatenate(out)


def _bezier(p0: np.ndarray, c: np.ndarray, p1: np.ndarray, density: float) -> np.ndarray:
    n = max(2, int(np.ceil(2.0 * np.linalg.norm(p1 - p0) / density)))
    t = np.linspace(0.0, 1.0, n)[:, None]
    return (1 - t) ** 2 * p0 + 2 * (1 - t) * t * c + t**2 * p1


def make_grid_map(
    n_blocks: int = 3,
    block: float = 120.0,
    lanes_per_dir: int = 2,
    lane_width: float = 3.5,
    chunk: tuple[float, float] = (20.0, 50.0),
    density: float = 1.0,
    rotation_deg: float = 7.0,
    seed: int = 0,
) -> tuple[dict[str, np.ndarray], dict[str, list[str]]]:
    """A grid of two-way roads (right-hand traffic) with lanes cut into random chunks and intersection
    connectors (straight, left from the inner lane, right from the outer lane); (centerlines, successors)."""
    rng = np.random.default_rng(seed)
    lines: dict[str, np.ndarray] = {}
    succ: dict[str, list[str]] = {}
    half = lanes_per_dir * lane_width + 2.0  # m, intersection half size
    dirs = [np.array(d, dtype=float) for d in ((1, 0), (0, 1), (-1, 0), (0, -1))]
    incoming, outgoing = {}, {}  # (node, dir index, lane k) -> lane id
    for i in range(n_blocks + 1):
        for j in range(n_blocks + 1):
            for di, d in enumerate(dirs):
                ni, nj = i + int(d[0]), j + int(d[1])
                if not (0 <= ni <= n_blocks and 0 <= nj <= n_blocks):
                    continue
                for k in range(lanes_per_dir):
                    off = (k + 0.5) * lane_width * (-(_LEFT @ d))  # to the right of travel
                    a = np.array([i, j]) * block + half * d + off
                    length = block - 2 * half
                    cuts = [0.0]
                    while length - cuts[-1] > chunk[1]:
                        cuts.append(cuts[-1] + rng.uniform(*chunk))
                    cuts.append(length)
                    ids = [f"r{i}{j}{di}k{k}c{c}" for c in range(len(cuts) - 1)]
                    for c, lane_id in enumerate(ids):
                        lines[lane_id] = _polyline(np.stack([a + cuts[c] * d, a + cuts[c + 1] * d]), density)
                        succ[lane_id] = ids[c + 1 : c + 2]
                    outgoing[((i, j), di, k)] = ids[0]
                    incoming[((ni, nj), di, k)] = ids[-1]
    for (node, di, k), last in incoming.items():
        turns = [(di, k, k), ((di + 1) % 4, 0, 0), ((di - 1) % 4, lanes_per_dir - 1, lanes_per_dir - 1)]
        for do, k_in, k_out in turns:
            if k != k_in or (node, do, k_out) not in outgoing:
                continue
            first = outgoing[(node, do, k_out)]
            p0, p1 = lines[last][-1], lines[first][0]
            if do == di:
                line = _polyline(np.stack([p0, p1]), density)
            else:
                line = _bezier(p0, p0 + dirs[di] * float(np.dot(p1 - p0, dirs[di])), p1, density)
            conn = f"x{last}to{first}"
            lines[conn], succ[conn] = line, [first]
            succ[last].append(conn)
    c, s = np.cos(np.radians(rotation_deg)), np.sin(np.radians(rotation_deg))
    rot = np.array([[c, -s], [s, c]])
    return {k: v @ rot.T for k, v in lines.items()}, succ


def random_agents(centerlines: dict[str, np.ndarray], n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """n agents near random lane points: (positions (n, 2), directions (n, 2)); a few are off the lane,
    reversed or stationary, so every drop reason occurs."""
    rng = np.random.default_rng(seed)
    ids = sorted(centerlines)
    lengths = np.array([np.linalg.norm(np.diff(centerlines[k], axis=0), axis=1).sum() for k in ids])
    picks = rng.choice(len(ids), size=n, p=lengths / lengths.sum())
    pos, vel = np.zeros((n, 2)), np.zeros((n, 2))
    for a, lane in enumerate(picks):
        line = centerlines[ids[lane]]
        i = rng.integers(len(line) - 1)
        seg = line[i + 1] - line[i]
        tangent = seg / np.linalg.norm(seg)
        lateral = rng.normal(0.0, 0.7) if rng.random() > 0.05 else rng.choice([-1, 1]) * rng.uniform(2.5, 6)
        pos[a] = line[i] + rng.random() * seg + lateral * (_LEFT @ tangent)
        ang = np.radians(rng.normal(0.0, 15.0)) + (np.pi if rng.random() < 0.05 else 0.0)
        speed = 0.0 if rng.random() < 0.03 else rng.uniform(0.5, 8.0)
        vel[a] = speed * np.array([[np.cos(ang), -np.sin(ang)], [np.sin(ang), np.cos(ang)]]) @ tangent
    return pos, vel


def same_result(
    a: tuple[LaneSelection | None, str | None], b: tuple[LaneSelection | None, str | None], atol: float = 1e-9
) -> bool:
    """Whether two (selection, reason) results agree: reason, mask, lane ids, points and nearest points."""
    (sa, ra), (sb, rb) = a, b
    if ra != rb or (sa is None) != (sb is None):
        return False
    if sa is None:
        return True
    return (
        sa.lane_ids == sb.lane_ids
        and np.array_equal(sa.mask, sb.mask)
        and np.allclose(sa.points, sb.points, rtol=0, atol=atol)
        and np.allclose(sa.nearest, sb.nearest, rtol=0, atol=atol)
    )


def main() -> None:
    from _timing import load, load_note, ratio_line  # here, not at the top: tests import this file for its map helpers

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--blocks", type=int, default=3, help="grid blocks per side of the synthetic city")
    parser.add_argument("--agents", type=int, default=1000)
    parser.add_argument("--chunks", type=int, default=10, help="agent chunks, each timed with every method in turn")
    parser.add_argument("--extension", nargs="+", default=["geometric", "graph"])
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    raw, succ = make_grid_map(n_blocks=args.blocks, seed=args.seed)
    t0 = time.perf_counter()
    index = LaneIndex(raw, successors=succ)
    build_s = time.perf_counter() - t0
    pos, vel = random_agents(raw, args.agents, seed=args.seed)
    chunks = np.array_split(np.arange(args.agents), args.chunks)
    print(
        f"map: {len(index)} lanes ({sum(len(v) for v in index.resampled.values())} centre points), "
        f"index built in {build_s * 1e3:.1f} ms; {args.agents} agents in {args.chunks} interleaved chunks; "
        f"{load_note()}"
    )
    print(f"{'extension':<10} {'method':<18} {'agents/s':>10} {'ms/agent':>9} {'x naive':>8}")
    lines = []
    for ext in args.extension:
        kw = dict(extension=ext, successors=succ)
        cold, warm = LaneIndex(raw, successors=succ), LaneIndex(raw, successors=succ)
        for p, v in zip(pos, vel):  # warm: every agent's lanes already met once
            warm.select(p, v, extension=ext)
        methods = {
            "select_lanes": lambda p, v, kw=kw: select_lanes_with_reason(p, v, index.resampled, **kw),
            "LaneIndex (cold)": lambda p, v, i=cold, e=ext: i.select(p, v, extension=e),
            "LaneIndex (warm)": lambda p, v, i=warm, e=ext: i.select(p, v, extension=e),
        }
        times = {m: [] for m in methods}
        results: dict[str, list] = {m: [None] * args.agents for m in methods}
        before = load()
        for i, chunk in enumerate(chunks):
            for m in methods if i % 2 == 0 else reversed(methods):
                t0 = time.perf_counter()
                out = [methods[m](pos[a], vel[a]) for a in chunk]
                times[m].append(time.perf_counter() - t0)
                for a, res in zip(chunk, out):
                    results[m][a] = res
        after = load()
        naive = results["select_lanes"]
        for m in methods:
            bad = sum(not same_result(a, b) for a, b in zip(naive, results[m]))
            if bad:
                raise SystemExit(f"{m} differs from select_lanes on {bad} agents ({ext})")
        total = {m: sum(t) for m, t in times.items()}
        for m, t in total.items():
            print(
                f"{ext:<10} {m:<18} {args.agents / t:>10.0f} {t / args.agents * 1e3:>9.3f} "
                f"{total['select_lanes'] / t:>8.1f}"
            )
            if m != "select_lanes":
                short = "index-" + m.split("(")[1].rstrip(")")
                lines.append(
                    ratio_line(f"lanes {ext}", short, "select_lanes", times["select_lanes"], times[m], before, after)
                )
        reasons = Counter(r or "selected" for _, r in naive)
        print(f"{'':<10} outcomes: {dict(sorted(reasons.items()))}; all {args.agents} identical")
    for offset in (0.0, 1.5):
        share = chained_side_share(index, succ, pos, vel, offset)
        print(
            f"min_side_offset={offset}: {share:.0%} of selected agents have a side lane that is the "
            f"middle lane's own successor/predecessor chunk"
        )
    print("\n".join(lines))


def chained_side_share(
    index: LaneIndex, succ: dict[str, list[str]], pos: np.ndarray, vel: np.ndarray, min_side_offset: float
) -> float:
    """Share of selections whose left or right lane is graph-adjacent to the middle lane (a diagnostic of
    the paper's side rule on chunked maps)."""
    pred: dict[str, set[str]] = {}
    for a, nxt in succ.items():
        for b in nxt:
            pred.setdefault(b, set()).add(a)
    hits = total = 0
    for p, v in zip(pos, vel):
        sel, _ = index.select(p, v, min_side_offset=min_side_offset)
        if sel is None:
            continue
        mid = sel.lane_ids[1][0]
        near = set(succ.get(mid, ())) | pred.get(mid, set())
        hits += any(ids is not None and ids[0] in near for ids in (sel.lane_ids[0], sel.lane_ids[2]))
        total += 1
    return hits / max(total, 1)


if __name__ == "__main__":
    main()
