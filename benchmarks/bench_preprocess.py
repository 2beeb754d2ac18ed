"""Benchmark pre-processing, Scene -> cached sample arrays, on a synthetic nuScenes-format world:
(a) the reference path, written here as a plain loop (select_lanes per agent on the resampled centrelines,
one SceneRaster.patch per sample) vs (b) production `process_scene` (LaneIndex, batched raster), each in a
fresh process (own peak RSS), single core; checks equal outputs; (c) `build_cache` with 2 workers end to end.
Extrapolates to nuScenes trainval. Every figure is printed with the 1-minute load average it was measured
under (before-after; compare with the core count): on a shared machine a "missed" goal under load is not a
verdict, and the RATIO lines (benchmarks/_timing.py) carry the load too.

    python benchmarks/bench_preprocess.py [--scenes 16] [--reference-scenes 4] [--dataroot DIR]
"""

from __future__ import annotations

import argparse
import os
import pickle
import resource
import tempfile
import time
from collections import Counter
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path

import numpy as np
from _timing import load, load_note, ratio_line

from mtpp.data.lane_geometry import resample_lanes
from mtpp.data.lanes_reference import select_lanes_with_reason
from mtpp.data.raster import SceneRaster
from mtpp.data.samples import (
    ARRAY_FIELDS,
    ProcessConfig,
    SampleInputs,
    agent_direction,
    frame_rotation,
    process_scene,
    sample_row,
    scene_bounds,
    stack_rows,
    track_series,
)
from mtpp.domain import Scene

TRAINVAL_SCENES, KEYFRAMES, VEHICLES = 850, 40, 30  # assumption for the extrapolation (see README)


def reference_scene(scene: Scene, cfg: ProcessConfig) -> tuple[dict[str, np.ndarray], Counter]:
    """process_scene's steps as a straightforward loop with the reference lane selection and raster."""
    counts: Counter = Counter()
    H, T = cfg.history_steps, cfg.future_steps
    lanes, _skipped = resample_lanes(scene.lanes.centerlines, cfg.spacing)
    raster = None
    if cfg.raster_size > 0 and scene.drivable is not None:
        raster = SceneRaster(scene.drivable, scene_bounds(scene, cfg.raster_extent), cfg.raster_resolution)
    rows: dict[str, list] = {k: [] for k in ARRAY_FIELDS if k != "scene"}
    inst_idx = -1
    for track in scene.tracks.values():
        if not track.is_vehicle or track.category == "vehicle.ego":
            continue
        finite, xy, xy_target = track_series(track, scene.dt, cfg)
        inst_idx += 1
        for t in range(H, scene.num_steps - T):
            if not finite[t - H : t + 1 + T].all():
                continue
            counts["candidates"] += 1
            pos = xy[t]
            direction = agent_direction(xy, track.heading, t, cfg.min_direction_speed * scene.dt)
            sel, reason = select_lanes_with_reason(
                pos,
                direction,
                lanes,
                cfg.max_angle_deg,
                cfg.points_ahead,
                cfg.spacing,
                cfg.on_lane_distance,
                extension=cfg.extension,
                successors=scene.lanes.successors,
                radius=cfg.lane_radius,
                max_join_distance=cfg.max_join_distance,
                min_side_offset=cfg.min_side_offset,
            )
            if sel is None:
                counts[f"dropped_{reason}"] += 1
                continue
            inputs = SampleInputs(pos, frame_rotation(xy, track.heading, t, cfg), direction, xy[t - H : t + 1], sel)
            row = sample_row(
                inputs, xy_target[t + 1 : t + 1 + T], (track.heading[t], track.heading[t + T]), cfg, scene.dt
            )
            for k, v in row.items():
                rows[k].append(v)
            rows["instance"].append(inst_idx)
            rows["keyframe"].append(t)
            R = cfg.raster_size
            patch = (
                raster.patch(pos, row["rotation"], size=R, extent_m=cfg.raster_extent)
                if raster is not None
                else np.zeros((R, R), np.uint8)
            )
            rows["raster"].append(np.packbits(patch.reshape(-1).astype(bool)))
    counts["kept"] += len(rows["history"])
    arrays = stack_rows({k: v for k, v in rows.items() if k != "raster"}, cfg)
    R = cfg.raster_size
    arrays["raster"] = np.stack(rows["raster"]) if rows["raster"] else np.zeros((0, (R * R + 7) // 8), np.uint8)
    return arrays, counts


def _run(method: str, scenes_file: str, n_scenes: int, cfg: dict) -> dict:
    """In a fresh process: load the scenes, process them with `method`, report time and peak RSS."""
    scenes = pickle.loads(Path(scenes_file).read_bytes())[:n_scenes]
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    pcfg = ProcessConfig(**cfg)
    reference_scene(scenes[0], pcfg) if method == "reference" else process_scene(scenes[0], pcfg)  # warm-up
    start = time.perf_counter()
    out, counts = [], Counter()
    for s in scenes:
        if method == "reference":
            arrays, c = reference_scene(s, pcfg)
        else:
            arrays, _inst, c = process_scene(s, pcfg)
        out.append(arrays)
        counts.update(c)
    seconds = time.perf_counter() - start
    return {
        "seconds": seconds,
        "arrays": out,
        "candidates": counts["candidates"],
        "kept": counts["kept"],
        "rss_mib": rss0 / 1024,
        "peak_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    }


def _build_cache(scenes_file: str, cfg: dict, folder: str, workers: int) -> dict:
    from mtpp.data.cache import build_cache

    scenes = pickle.loads(Path(scenes_file).read_bytes())
    start = time.perf_counter()
    build_cache(
        iter(scenes), ProcessConfig(**cfg), Path(folder), source={"bench": True}, num_workers=workers, total=len(scenes)
    )
    return {
        "seconds": time.perf_counter() - start,
        "peak_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    }


def in_subprocess(fn, *args):
    """fn(*args) in a fresh process; its result dict gains "load": (load average before, after)."""
    before = load()
    with ProcessPoolExecutor(1, mp_context=get_context("spawn")) as pool:
        out = pool.submit(fn, *args).result()
    return {**out, "load": (before, load())}


def compare(a: list[dict], b: list[dict]) -> float:
    """Largest difference over all arrays of all scenes (0 = bit-identical); raises on shape/bool mismatch."""
    worst = 0.0
    for x, y in zip(a, b, strict=True):
        for k in ARRAY_FIELDS:
            if k == "scene":
                continue
            if x[k].shape != y[k].shape:
                raise SystemExit(f"{k}: shapes differ {x[k].shape} vs {y[k].shape}")
            worst = max(worst, float(np.abs(x[k].astype(np.float64) - y[k].astype(np.float64)).max(initial=0.0)))
    return worst


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenes", type=int, default=16, help="scenes to generate (ignored with --dataroot)")
    parser.add_argument("--reference-scenes", type=int, default=4, help="scenes timed with the slow reference")
    parser.add_argument("--dataroot", help="an existing nuScenes-format dataroot instead of a generated world")
    parser.add_argument("--version", default="v1.0-trainval")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    cfg = ProcessConfig().to_dict()  # conf/data/_process.yaml defaults
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        from mtpp.sources.nusc import NuScenesSource

        if args.dataroot is None:
            from mtpp.world import generate_world

            t0 = time.perf_counter()
            summary = generate_world(tmp / "world", scenes=args.scenes, seed=args.seed, version=args.version)
            print(
                f"generated {args.scenes} scenes ({summary['lanes']} lane chunks, {summary['vehicles']} moving "
                f"vehicles) in {time.perf_counter() - t0:.0f} s"
            )
        root = args.dataroot or tmp / "world"
        scenes = list(NuScenesSource(root, version=args.version).scenes())
        print(load_note())
        (tmp / "scenes.pkl").write_bytes(pickle.dumps(scenes))
        n_ref = min(args.reference_scenes, len(scenes))
        ref = in_subprocess(_run, "reference", str(tmp / "scenes.pkl"), n_ref, cfg)
        prod_ref = in_subprocess(_run, "production", str(tmp / "scenes.pkl"), n_ref, cfg)
        diff = compare(ref["arrays"], prod_ref["arrays"])
        prod = in_subprocess(_run, "production", str(tmp / "scenes.pkl"), len(scenes), cfg)
        cache2 = in_subprocess(_build_cache, str(tmp / "scenes.pkl"), cfg, str(tmp / "cache"), 2)
    n_all = prod["candidates"]
    rows = [
        (f"(a) reference, 1 core, {n_ref} scenes", ref, ref["candidates"], 1),
        (f"(b) process_scene, 1 core, {n_ref} scenes", prod_ref, prod_ref["candidates"], 1),
        (f"(b) process_scene, 1 core, {len(scenes)} scenes", prod, n_all, 1),
        (f"(c) build_cache 2 workers, {len(scenes)} scenes", cache2, n_all, 2),
    ]
    print(
        f"\n{len(scenes)} scenes; {n_all} candidate agent-samples ({prod['kept']} kept); outputs of (a) and (b) "
        f"on {n_ref} scenes: max |diff| {diff:.1e}, counts {ref['kept']} vs {prod_ref['kept']} kept"
    )
    cores = len(os.sched_getaffinity(0))
    print(
        f"{'method':<44} {'cand/s':>9} {'cand/s/core':>11} {'ms/scene':>9} {'peak RSS MiB':>13} {'ratio':>7} "
        f"{'load':>9}"
    )
    base = ref["candidates"] / ref["seconds"]
    for name, r, n, workers in rows:
        rate = n / r["seconds"]
        n_sc = n_ref if "(a)" in name or f"{n_ref} scenes" in name else len(scenes)
        print(
            f"{name:<44} {rate:>9.0f} {rate / workers:>11.0f} {r['seconds'] / n_sc * 1e3:>9.0f} "
            f"{r['peak_mib']:>13.0f} {rate / base:>7.1f} {'{:.1f}-{:.1f}'.format(*r['load']):>9}"
        )
    total = TRAINVAL_SCENES * VEHICLES * (KEYFRAMES - cfg["history_steps"] - cfg["future_steps"])
    per_core = n_all / prod["seconds"]
    for name, rate in (
        ("reference", 2 * base),
        ("process_scene", 2 * per_core),
        ("build_cache 2 workers (measured)", n_all / cache2["seconds"]),
    ):
        print(f"trainval extrapolation, {name} on 2 cores: {total} candidates -> {total / rate / 60:.1f} min")
    busy = max(prod["load"]) > cores - 0.5  # other jobs shared the cores (the run itself adds 1)
    verdict = "met" if per_core >= 2000 else "not met here (under load: rerun on a quiet machine)" if busy else "missed"
    print(
        f"goal >= 2000 candidate agent-samples/s per core: {verdict} ({per_core:.0f}/core, measured at load "
        f"{prod['load'][0]:.1f}-{prod['load'][1]:.1f} on {cores} cores); trainval < 10 min on 2 cores: "
        f"{'met' if total / (n_all / cache2['seconds']) < 600 else 'missed'} "
        f"(load {cache2['load'][0]:.1f}-{cache2['load'][1]:.1f})"
    )
    t_ref, t_prod = [ref["seconds"] / ref["candidates"]], [prod_ref["seconds"] / prod_ref["candidates"]]
    print(
        ratio_line(
            "preprocess per candidate",
            "process_scene",
            "reference",
            t_ref,
            t_prod,
            min(ref["load"][0], prod_ref["load"][0]),
            max(ref["load"][1], prod_ref["load"][1]),
        )
    )
    if diff > 0 or ref["kept"] != prod_ref["kept"]:
        raise SystemExit("reference and production outputs differ")


if __name__ == "__main__":
    main()
