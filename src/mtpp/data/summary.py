"""`mtpp-data`: a one-screen summary of a data source (scenes, keyframes, vehicles, lanes), through the same adapters;
with `--process`, also the lane processing's drop counts (default rules, or `--paper-lanes`), moving ones included."""
from __future__ import annotations

import argparse
import sys

import numpy as np

from mtpp.errors import MTPPError


def summarize(scenes) -> dict:
    rows = []
    for s in scenes:
        vehicles = [t for t in s.tracks.values() if t.is_vehicle and t.category != "vehicle.ego"]
        with_succ = sum(1 for v in s.lanes.successors.values() if v)
        rows.append((s.name, s.map_name, s.num_steps, len(vehicles), len(s.tracks) - len(vehicles), len(s.lanes), with_succ))
    return {"rows": rows, "scenes": len(rows), "keyframes": int(sum(r[2] for r in rows)),
            "vehicles": int(sum(r[3] for r in rows)), "lanes": int(sum(r[5] for r in rows))}


def make_source(kind: str, dataroot: str, version: str):
    if kind == "nuscenes":
        from mtpp.sources.nusc import NuScenesSource

        return NuScenesSource(dataroot, version=version)
    if kind == "scenarionet":
        from mtpp.sources.scenarionet import ScenarioNetSource

        return ScenarioNetSource(dataroot)
    from mtpp.sources.synthetic import SyntheticSource

    return SyntheticSource(dataroot, version=version)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--source", choices=["synthetic", "nuscenes", "scenarionet"], default="synthetic")
    p.add_argument("--dataroot", default="data/worlds", help="data folder (synthetic: where worlds are generated)")
    p.add_argument("--version", default="v1.0-trainval")
    p.add_argument("--max-rows", type=int, default=20)
    p.add_argument("--process", action="store_true", help="also run the lane processing and print its drop counts")
    p.add_argument("--paper-lanes", action="store_true",
                   help="with --process: the paper-literal lane rules (on_lane=centreline, no backtracking, "
                        "drop on an unextendable side lane)")
    a = p.parse_args(argv)
    try:
        scenes = list(make_source(a.source, a.dataroot, a.version).scenes())
        summary = summarize(scenes)
        counts = process_counts(scenes, a.paper_lanes) if a.process else None
    except MTPPError as e:
        print(f"mtpp: error: {e}", file=sys.stderr)
        sys.exit(2)
    print(f"{'scene':<14}{'map':<26}{'keyframes':>10}{'vehicles':>10}{'others':>8}{'lanes':>8}{'w/ succ':>9}")
    for r in summary["rows"][: a.max_rows]:
        print(f"{r[0]:<14}{r[1]:<26}{r[2]:>10}{r[3]:>10}{r[4]:>8}{r[5]:>8}{r[6]:>9}")
    if len(summary["rows"]) > a.max_rows:
        print(f"... {len(summary['rows']) - a.max_rows} more")
    print(f"total: {summary['scenes']} scenes, {summary['keyframes']} keyframes, {summary['vehicles']} vehicles, "
          f"{summary['lanes']} lanes (mean {np.mean([r[2] for r in summary['rows']] or [0]):.1f} keyframes/scene)")
    if counts is not None:
        print("lane processing (" + ("paper-literal lane rules" if a.paper_lanes else "default data.process") + "; "
              "moving = more than 3 m in the 6 s future):")
        for k, v in sorted(counts.items()):
            print(f"  {k:<40}{v:>10,}")


def process_counts(scenes, paper_lanes: bool = False) -> dict[str, int]:
    """The processing report's drop counts over `scenes` (no raster), with the default or paper-literal lane rules."""
    from collections import Counter

    from mtpp.data.samples import ProcessConfig, process_scene

    rules = dict(on_lane="centreline", extension_backtrack=False, unextendable_side="drop") if paper_lanes else {}
    cfg = ProcessConfig(raster_size=0, **rules)
    total: Counter = Counter()
    for scene in scenes:
        total.update(process_scene(scene, cfg)[2])
    return dict(total)


if __name__ == "__main__":
    main()
