"""`mtpp-world`: generate the synthetic nuScenes-format world, print a one-screen summary, optionally plot
one map with its lanes (arrows give the direction) and the annotated tracks."""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from mtpp.errors import MTPPError
from mtpp.sources.world import MAP_NAMES, check_world_params, generate_world


def plot_world(dataroot: str | Path, out_png: str | Path, *, map_name: str | None = None,
               version: str = "v1.0-trainval") -> str:
    """Save a figure of one generated map (default: the first with scenes); returns the map name."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from nuscenes.map_expansion.map_api import NuScenesMap

    root = Path(dataroot)
    tables = {t: json.loads((root / version / f"{t}.json").read_text())
              for t in ("log", "scene", "sample", "sample_annotation", "instance", "category")}
    loc = {lg["token"]: lg["location"] for lg in tables["log"]}
    scene_map = {s["token"]: loc[s["log_token"]] for s in tables["scene"]}
    map_name = map_name or scene_map[tables["scene"][0]["token"]]
    nmap = NuScenesMap(dataroot=str(root), map_name=map_name)

    fig, ax = plt.subplots(figsize=(12, 10))
    for rec in nmap.drivable_area:
        for pt in rec["polygon_tokens"]:
            poly = nmap.extract_polygon(pt)
            ax.fill(*poly.exterior.xy, color="0.88", zorder=0)
            for hole in poly.interiors:
                ax.fill(*hole.xy, color="white", zorder=0)
    tokens = [r["token"] for r in nmap.lane] + [r["token"] for r in nmap.lane_connector]
    lanes = nmap.discretize_lanes(tokens, resolution_meters=1.0)
    is_conn = {r["token"] for r in nmap.lane_connector}
    for tok, poses in lanes.items():
        p = np.asarray(poses)
        if len(p) < 2:
            continue
        ax.plot(p[:, 0], p[:, 1], color="tab:orange" if tok in is_conn else "tab:blue", lw=0.6, zorder=1)
        m = len(p) // 2
        ax.arrow(p[m, 0], p[m, 1], np.cos(p[m, 2]) * 2.0, np.sin(p[m, 2]) * 2.0, head_width=1.5,
                 color="k", lw=0, zorder=2)
    scene_of_sample = {s["token"]: s["scene_token"] for s in tables["sample"]}
    cat = {c["token"]: c["name"] for c in tables["category"]}
    inst_cat = {i["token"]: cat[i["category_token"]] for i in tables["instance"]}
    tracks: dict[str, list] = {}
    for a in tables["sample_annotation"]:
        if scene_map[scene_of_sample[a["sample_token"]]] == map_name:
            tracks.setdefault(a["instance_token"], []).append(a["translation"][:2])
    for inst, xy in tracks.items():
        xy = np.asarray(xy)
        c = inst_cat[inst]
        color = "tab:green" if c.startswith("human") else "tab:red"
        ax.plot(xy[:, 0], xy[:, 1], color=color, lw=0.8, zorder=3)
        ax.plot(xy[-1, 0], xy[-1, 1], "o", color=color, ms=2, zorder=3)
    ax.set_aspect("equal")
    ax.set_title(f"{map_name}: {len(nmap.lane)} lanes, {len(nmap.lane_connector)} connectors "
                 f"(blue lanes, orange connectors, red vehicles, green pedestrians)")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    fig.tight_layout()
    fig.savefig(out_png, dpi=130)
    plt.close(fig)
    return map_name


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="mtpp-world", description=__doc__)
    ap.add_argument("--out", required=True, help="dataroot folder to write")
    ap.add_argument("--scenes", type=int, default=60)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--keyframes", type=int, default=40, help="samples per scene (0.5 s apart)")
    ap.add_argument("--density", type=float, default=20.0, help="vehicles per km of lane")
    ap.add_argument("--missing-connectors", type=float, default=0.05, help="fraction left out of the map")
    ap.add_argument("--turn-ratio", type=float, default=1 / 6, help="planned turns per straight crossing")
    ap.add_argument("--noise", type=float, default=0.3, help="largest annotation noise std (m)")
    ap.add_argument("--maps", nargs="+", default=["boston-seaport", "singapore-onenorth"], choices=MAP_NAMES)
    ap.add_argument("--version", default="v1.0-trainval")
    ap.add_argument("--plot", default=None, help="also save a PNG of the first map with lanes and tracks")
    args = ap.parse_args(argv)
    params = dict(scenes=args.scenes, seed=args.seed, keyframes=args.keyframes, density=args.density,
                  missing_connectors=args.missing_connectors, turn_ratio=args.turn_ratio, noise=args.noise,
                  maps=tuple(args.maps), version=args.version)
    try:
        check_world_params(params, prefix="--")
        out = Path(args.out)
        if out.exists() and not out.is_dir():
            raise MTPPError(f"--out {out}: exists and is not a folder")
        try:
            s = generate_world(out, **params)
        except OSError as e:
            raise MTPPError(f"{e.filename or out}: cannot write the world ({e.strerror or e})") from e
    except MTPPError as e:
        print(f"mtpp: error: {e}", file=sys.stderr)
        return 2
    print(f"mtpp-world: wrote {s['dataroot']} ({s['version']}) in {s['seconds']:.1f} s")
    print(f"  scenes        {s['scenes']} x {s['keyframes']} keyframes on {', '.join(s['maps'])}")
    print(f"  map           {s['lanes']} lanes, {s['connectors']} connectors ({s['connectors_missing']} left out)")
    print(f"  agents        {s['vehicles']} vehicle tracks, {s['parked']} parked, {s['pedestrians']} pedestrians")
    print(f"  samples       {s['agent_samples']} agent-samples (4 past + 12 future), "
          f"{s['prediction_tokens']} prediction tokens, {s['annotations']} annotations")
    print(f"  routes        {s['turns']} turns : {s['straights']} straight "
          f"(1:{s['straights'] / max(1, s['turns']):.1f})")
    if args.plot:
        name = plot_world(args.out, args.plot, version=args.version)
        print(f"  plot          {args.plot} ({name})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
