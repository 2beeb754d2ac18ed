"""How much a data source looks like real traffic: window statistics of its vehicles, side by side.

    python -m mtpp.report.realism default /path/to/scenarionet-scenes      (also `mtpp-realism`)

Every source is read through its own adapter (the synthetic world through the nuScenes devkit), so the
statistics describe exactly what training sees. A *window* is a vehicle (not the ego) at keyframe t with
valid raw positions at t-4 .. t+12 (2 s of history, 6 s of future at 2 Hz); every statistic is computed on the
raw annotations, without smoothing:

    stationary noise  |x[t+1] - 2 x[t] + x[t-1]| (m) of windows that move < 1 m between t-4 and t+12
    moving            |x[t+12] - x[t]| > 3 m
    speed             |x[t+1] - x[t-1]| / 2dt (m/s) at t, of moving windows
    turn              |heading[t+12] - heading[t]| > 30 deg, among moving windows (annotated headings)
    curvature         that heading change / the 6 s path length (deg/m), of moving windows
    stop-and-go       speed at t > 2 m/s and, within the 6 s, a speed < 0.5 m/s; among windows with speed > 2 m/s
    lane distance     distance of x[t] to the nearest lane or connector centreline (m), of moving windows
    on-lane moving    the moving share among windows within 2 m of a centreline (those MTPP's samples come from)
    CV FDE@6s         |x[t] + 12 (x[t] - x[t-1]) - x[t+12]| (m), over all windows; also over the fast windows
                      (moving, speed > 8 m/s): how often fast traffic brakes or turns; and its along-track
                      part, mean over the fast windows (< 0: they end behind CV, i.e. they slow down)

`BOUNDS` are the ratios to the real scenes that the default world must meet (checked by `within_bounds`).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from mtpp.domain import Scene
from mtpp.errors import MTPPError

HISTORY, FUTURE = 4, 12  # keyframes: 2 s and 6 s at 2 Hz
MOVING_M = 3.0  # m in 6 s
STATIONARY_M = 1.0  # m in the 8 s window
ON_LANE_M = 2.0  # m from a centreline: the windows lane processing can keep (data.process.on_lane_distance)
TURN_DEG = 30.0
GO_MPS, STOP_MPS = 2.0, 0.5
BRAKE_RATIO = 0.7  # a window brakes when its speed at the end of the 6 s is below this share of its speed at t
FAST_MPS = 8.0  # m/s at the current keyframe: the fast windows, whose CV error says how eventful fast driving is

# name -> (label, format); the order of the printed table
STATS = {
    "windows": ("windows (2 s + 6 s)", "{:.0f}"),
    "vehicles_per_scene": ("vehicles per scene", "{:.1f}"),
    "noise_p50": ("stationary noise p50 (m)", "{:.3f}"),
    "noise_p90": ("stationary noise p90 (m)", "{:.3f}"),
    "stationary_share": ("stationary share (< 1 m in 8 s)", "{:.1%}"),
    "moving_share": ("moving share (> 3 m in 6 s)", "{:.1%}"),
    "speed_p50": ("moving speed p50 (m/s)", "{:.2f}"),
    "speed_p90": ("moving speed p90 (m/s)", "{:.2f}"),
    "turn_share": ("turns > 30 deg among moving", "{:.1%}"),
    "curvature_mean": ("curvature of moving, mean (deg/m)", "{:.3f}"),
    "curvature_p90": ("curvature of moving, p90 (deg/m)", "{:.3f}"),
    "stop_and_go": ("stop-and-go among v > 2 m/s", "{:.1%}"),
    "onlane_moving_share": ("moving share within 2 m of a centreline", "{:.1%}"),
    "lane_distance_p50": ("moving: distance to centreline p50 (m)", "{:.2f}"),
    "lane_distance_p90": ("moving: distance to centreline p90 (m)", "{:.2f}"),
    "cv_fde6": ("CV FDE@6s over all windows (m)", "{:.2f}"),
    "fast_share": ("fast share (> 8 m/s) among moving", "{:.1%}"),
    "cv_fde6_fast": ("CV FDE@6s of fast windows (m)", "{:.2f}"),
    "cv_along6_fast": ("fast windows at 6 s: along-track gap to CV (m, < 0 behind: braking)", "{:.2f}"),
    "brake_share_slow": ("2-8 m/s: braking share (speed at 6 s < 0.7x)", "{:.1%}"),
    "brake_share_fast": ("> 8 m/s: braking share (speed at 6 s < 0.7x)", "{:.1%}"),
    "turn_share_slow": ("2-8 m/s: turns > 30 deg", "{:.1%}"),
    "turn_share_fast": ("> 8 m/s: turns > 30 deg", "{:.1%}"),
    "cv_fde6_slow": ("CV FDE@6s of 2-8 m/s windows (m)", "{:.2f}"),
    "cv_along6_slow": ("2-8 m/s at 6 s: along-track gap to CV (m)", "{:.2f}"),
}
# statistic -> (lowest, highest) ratio of a source to the real scenes (issue "Real traffic")
BOUNDS = {
    "moving_share": (0.7, 1.4),
    "onlane_moving_share": (0.7, 1.4),
    "speed_p50": (0.7, 1.4),
    "turn_share": (0.7, 1.4),
    "stop_and_go": (0.7, 1.4),
    "noise_p90": (0.5, 2.0),
    "lane_distance_p50": (0.5, 2.0),
    "cv_fde6": (0.7, 1.4),
    "speed_p90": (0.7, 1.4),  # not in the list: the fast tail decides the fast-road scenes
    # per speed band (issue "Real traffic, round 2"): what a network learns to extend a history into
    "brake_share_slow": (0.7, 1.4),
    "brake_share_fast": (0.7, 1.4),
    "turn_share_slow": (0.7, 1.4),
    "cv_along6_fast": (0.7, 1.4),
    "cv_fde6_fast": (0.7, 1.4),
}


def _wrap_deg(a: np.ndarray) -> np.ndarray:
    return np.degrees(np.abs((a + np.pi) % (2 * np.pi) - np.pi))


def _lane_distance(scene: Scene, points: np.ndarray) -> np.ndarray:
    """(N,) m from each point (N, 2) to the nearest centreline of the scene (inf without lanes)."""
    import shapely

    lines = [shapely.LineString(c) for c in scene.lanes.centerlines.values() if len(c) >= 2]
    if not lines or not len(points):
        return np.full(len(points), np.inf)
    tree = shapely.STRtree(lines)
    _idx, dist = tree.query_nearest(shapely.points(points), return_distance=True, all_matches=False)
    return dist


def scene_windows(scene: Scene) -> dict[str, np.ndarray]:
    """Per-window raw quantities of one scene's vehicles (arrays of equal length, one entry per window)."""
    out: dict[str, list] = {
        k: []
        for k in ("moved6", "moved8", "noise", "speed", "turn", "curv", "vmin", "vend", "cv_fde6", "cv_along6", "xy")
    }
    span = HISTORY + FUTURE + 1
    for track in scene.tracks.values():
        if not track.is_other_vehicle:
            continue
        ok = np.convolve(track.valid.astype(int), np.ones(span, int), "valid") == span  # window start is valid
        starts = np.flatnonzero(ok & np.isfinite(track.xy).all(1)[: len(ok)])
        if not len(starts):
            continue
        idx = starts[:, None] + np.arange(span)  # (W, 17) keyframes t-4 .. t+12
        xy = track.xy[idx]  # (W, 17, 2)
        t = HISTORY
        step = np.linalg.norm(np.diff(xy, axis=1), axis=-1)  # (W, 16)
        speed = np.linalg.norm(xy[:, 2:] - xy[:, :-2], axis=-1) / (2 * scene.dt)  # (W, 15) at t-3 .. t+11
        head = track.heading[idx]
        dh = _wrap_deg(head[:, t + FUTURE] - head[:, t])
        length = step[:, t:].sum(1)
        out["moved6"].append(np.linalg.norm(xy[:, t + FUTURE] - xy[:, t], axis=-1))
        out["moved8"].append(np.linalg.norm(xy[:, -1] - xy[:, 0], axis=-1))
        out["noise"].append(np.linalg.norm(xy[:, t + 1] - 2 * xy[:, t] + xy[:, t - 1], axis=-1))
        out["speed"].append(speed[:, t - 1])
        out["turn"].append(dh)
        out["curv"].append(np.where(length > 0, dh / np.maximum(length, 1e-9), 0.0))
        out["vmin"].append(speed[:, t:].min(1))  # speeds at t+1 .. t+11
        out["vend"].append(speed[:, -1])  # at t+11, the last centred speed of the 6 s
        last = xy[:, t] - xy[:, t - 1]  # (W, 2): the displacement CV extrapolates
        cv = xy[:, t] + FUTURE * last
        out["cv_fde6"].append(np.linalg.norm(cv - xy[:, t + FUTURE], axis=-1))
        unit = last / np.maximum(np.linalg.norm(last, axis=-1, keepdims=True), 1e-9)
        out["cv_along6"].append(((xy[:, t + FUTURE] - cv) * unit).sum(-1))  # > 0 ahead of CV, < 0 behind (braking)
        out["xy"].append(xy[:, t])
    arrays = {k: (np.concatenate(v) if v else np.zeros((0, 2) if k == "xy" else 0)) for k, v in out.items()}
    arrays["lane_distance"] = _lane_distance(scene, arrays["xy"])  # every window: also the on-lane share
    arrays["turn"] = np.where(np.isfinite(arrays["turn"]), arrays["turn"], np.nan)
    return arrays


def statistics(scenes: Iterable[Scene]) -> dict[str, float]:
    """The `STATS` of a source's scenes (NaN where a statistic has no windows)."""
    parts, vehicles, n_scenes = [], 0, 0
    for scene in scenes:
        n_scenes += 1
        vehicles += sum(t.is_other_vehicle for t in scene.tracks.values())
        parts.append(scene_windows(scene))
    if not parts:
        raise MTPPError("the source yielded no scenes")
    w = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    moving, still = w["moved6"] > MOVING_M, w["moved8"] < STATIONARY_M
    going = w["speed"] > GO_MPS
    fast = moving & (w["speed"] > FAST_MPS)

    def q(x: np.ndarray, p: float) -> float:
        x = x[np.isfinite(x)]
        return float(np.percentile(x, p)) if len(x) else math.nan

    def share(mask: np.ndarray, among: np.ndarray) -> float:
        return float(mask[among].mean()) if among.any() else math.nan

    turn = w["turn"]
    return {
        "windows": float(len(moving)),
        "vehicles_per_scene": vehicles / n_scenes,
        "noise_p50": q(w["noise"][still], 50),
        "noise_p90": q(w["noise"][still], 90),
        "stationary_share": share(still, np.ones_like(still)),
        "moving_share": share(moving, np.ones_like(moving)),
        "speed_p50": q(w["speed"][moving], 50),
        "speed_p90": q(w["speed"][moving], 90),
        "turn_share": share(turn > TURN_DEG, moving & np.isfinite(turn)),
        "curvature_mean": float(np.nanmean(w["curv"][moving])) if moving.any() else math.nan,
        "curvature_p90": q(w["curv"][moving], 90),
        "stop_and_go": share(w["vmin"] < STOP_MPS, going),
        "onlane_moving_share": share(moving, w["lane_distance"] < ON_LANE_M),
        "lane_distance_p50": q(w["lane_distance"][moving], 50),
        "lane_distance_p90": q(w["lane_distance"][moving], 90),
        "cv_fde6": float(w["cv_fde6"].mean()) if len(moving) else math.nan,
        "fast_share": share(w["speed"] > FAST_MPS, moving),
        "cv_fde6_fast": float(w["cv_fde6"][fast].mean()) if fast.any() else math.nan,
        "cv_along6_fast": float(w["cv_along6"][fast].mean()) if fast.any() else math.nan,
        **band_statistics(w, moving),
    }


def band_statistics(w: dict[str, np.ndarray], moving: np.ndarray) -> dict[str, float]:
    """Per speed band of the moving windows (slow: 2-8 m/s at t, fast: > 8 m/s): the braking share (the speed at
    the end of the 6 s below BRAKE_RATIO of the speed at t), the turn share, and the CV FDE@6s and along-track gap
    to CV at 6 s of the slow band (the fast band's are cv_fde6_fast and cv_along6_fast); NaN for an empty band."""
    out = {}
    bands = {
        "slow": moving & (w["speed"] > GO_MPS) & (w["speed"] <= FAST_MPS),
        "fast": moving & (w["speed"] > FAST_MPS),
    }
    for name, band in bands.items():
        turn = w["turn"][band]
        turn = turn[np.isfinite(turn)]
        out[f"brake_share_{name}"] = _mean(w["vend"][band] < BRAKE_RATIO * w["speed"][band])
        out[f"turn_share_{name}"] = _mean(turn > TURN_DEG)
    out["cv_fde6_slow"] = _mean(w["cv_fde6"][bands["slow"]])
    out["cv_along6_slow"] = _mean(w["cv_along6"][bands["slow"]])
    return out


def _mean(x: np.ndarray) -> float:
    return float(np.mean(x)) if len(x) else math.nan


def within_bounds(stats: dict[str, float], real: dict[str, float]) -> dict[str, tuple[float, bool]]:
    """statistic -> (ratio to the real value, inside `BOUNDS`)."""
    out = {}
    for key, (lo, hi) in BOUNDS.items():
        ratio = stats[key] / real[key] if real[key] else math.inf
        out[key] = (ratio, bool(lo <= ratio <= hi))
    return out


def table(named: dict[str, dict[str, float]], reference: str | None = None) -> str:
    """Markdown table, one column per source; with `reference`, a ratio column (and the bounds) per other source."""
    names = list(named)
    others = [n for n in names if n != reference] if reference else []
    head = ["statistic", *names] + [f"{n} / {reference}" for n in others] + (["bounds"] if others else [])
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for key, (label, fmt) in STATS.items():
        cells = [label] + [fmt.format(named[n][key]) if math.isfinite(named[n][key]) else "–" for n in names]
        for n in others:
            r = named[n][key] / named[reference][key] if abs(named[reference][key]) > 1e-6 else math.nan
            ok = key not in BOUNDS or BOUNDS[key][0] <= r <= BOUNDS[key][1]
            cells.append(f"{r:.2f}" + ("" if ok else " ✗") if math.isfinite(r) else "–")
        if others:
            cells.append("{}-{}x".format(*BOUNDS[key]) if key in BOUNDS else "")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def open_source(spec: str, data_dir: str = "data", world: dict | None = None):
    """A source from a command-line spec: `default` (the default synthetic world, generated on demand), a
    folder of ScenarioNet pickles, or a nuScenes-format dataroot (real or a generated world)."""
    from mtpp.errors import DataError

    if spec == "default":
        from mtpp.sources.synthetic import SyntheticSource

        return SyntheticSource(str(Path(data_dir) / "worlds"), world=world or {})
    root = Path(spec)
    if not root.is_dir():
        raise DataError(f"{root}: not a folder (give `default`, a ScenarioNet folder or a nuScenes dataroot)")
    versions = sorted(p.name for p in root.iterdir() if p.is_dir() and p.name.startswith("v1.0-"))
    if versions:
        from mtpp.sources.nusc import NuScenesSource

        return NuScenesSource(root, version=versions[-1] if "v1.0-trainval" not in versions else "v1.0-trainval")
    from mtpp.sources.scenarionet import ScenarioNetSource

    return ScenarioNetSource(root)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "sources",
        nargs="+",
        metavar="[LABEL=]SOURCE",
        help="`default` (the default synthetic world), a ScenarioNet folder, or a nuScenes dataroot",
    )
    p.add_argument("--reference", help="label of the source the others are compared with (default: the last)")
    p.add_argument("--data-dir", default="data", help="where the default world is generated (paths.data_dir)")
    p.add_argument("--json", help="also write the statistics to this JSON file")
    p.add_argument("--check", action="store_true", help="exit 1 if a source is outside BOUNDS of the reference")
    p.add_argument(
        "--world",
        nargs="+",
        default=[],
        metavar="KEY=VALUE",
        help="generator parameters of the `default` world (mtpp.world.world_defaults), e.g. speed=[7,24] scenes=200",
    )
    p.add_argument(
        "--world-seeds",
        nargs="+",
        type=int,
        metavar="SEED",
        help="the `default` world with each of these world seeds, a column each (default-seed<S>): a statistic of "
        "one world varies with its seed, so a calibration is judged on several",
    )


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(
        prog="mtpp-realism", description="Realism report: window statistics of data sources side by side."
    )
    add_arguments(p)
    run(p.parse_args(argv))


def world_params(items: list[str]) -> dict:
    """{key: value} of `--world KEY=VALUE` items (values read as YAML: numbers, lists), checked like world.*."""
    import yaml

    from mtpp.world import check_world_params

    params = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise MTPPError(f"--world {item!r}: expected KEY=VALUE, e.g. speed=[7,24]")
        params[key] = yaml.safe_load(value)
    check_world_params(params, prefix="--world ")
    return params


def run(a: argparse.Namespace) -> None:
    named = {}
    try:
        world = world_params(a.world)
        for spec in a.sources:
            label, _, path = spec.rpartition("=") if "=" in spec else (None, "", spec)
            label = label or (path if path == "default" else Path(path).name)
            seeds = a.world_seeds if path == "default" else None
            for seed in seeds or [None]:
                params = world if seed is None else {**world, "seed": seed}
                name = label if seed is None else f"{label}-seed{seed}"
                named[name] = statistics(open_source(path, a.data_dir, world=params).scenes())
    except MTPPError as e:
        print(f"mtpp: error: {e}", file=sys.stderr)
        sys.exit(2)
    reference = a.reference or list(named)[-1]
    if reference not in named:
        print(f"mtpp: error: --reference {reference!r} is not one of {list(named)}", file=sys.stderr)
        sys.exit(2)
    print(table(named, reference if len(named) > 1 else None))
    if a.json:
        from mtpp.cli import provenance

        Path(a.json).parent.mkdir(parents=True, exist_ok=True)
        Path(a.json).write_text(json.dumps({"sources": named, "reference": reference, **provenance()}, indent=1))
    if a.check and len(named) > 1:
        bad = [
            f"{n}: {k} {r:.2f}x"
            for n in named
            if n != reference
            for k, (r, ok) in within_bounds(named[n], named[reference]).items()
            if not ok
        ]
        if bad:
            print("outside the bounds: " + "; ".join(bad), file=sys.stderr)
            sys.exit(1)


if __name__ == "__main__":
    main()
