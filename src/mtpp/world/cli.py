"""`mtpp-world`: generate the synthetic nuScenes-format world, print a one-screen summary, optionally plot
one map with its lanes (arrows give the direction) and the annotated tracks."""

from __future__ import annotations

import argparse
import inspect
import json
import re
import sys
from pathlib import Path

import numpy as np

from mtpp.errors import MTPPError
from mtpp.world import MAP_NAMES, check_world_params, generate_world, world_defaults
from mtpp.world.traffic import Behaviour

_HELP = {
    "scenes": "scenes to write",
    "seed": "random seed",
    "keyframes": "samples per scene (0.5 s apart)",
    "missing_connectors": "fraction of lane connectors left out of the map",
    "block": "m, range of the street blocks' lengths along x (about 0.91 of it along y)",
}
# the help of each traffic parameter is its comment in `Behaviour` (one place documents it)
_COMMENTS = re.findall(r"^    (\w+): [^=]+= [^#]+#\s*(.+)$", inspect.getsource(Behaviour), re.M)
_HELP.update((k, h.replace("%", "%%")) for k, h in _COMMENTS)


def plot_world(
    dataroot: str | Path, out_png: str | Path, *, map_name: str | None = None, version: str = "v1.0-trainval"
) -> str:
    """Save a figure of one generated map (default: the first with scenes); returns the map name."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from nuscenes.map_expansion.map_api import NuScenesMap

    root = Path(dataroot)
    tables = {
        t: json.loads((root / version / f"{t}.json").read_text())
        for t in ("log", "scene", "sample", "sample_annotation", "instance", "category")
    }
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
        ax.arrow(
            p[m, 0], p[m, 1], np.cos(p[m, 2]) * 2.0, np.sin(p[m, 2]) * 2.0, head_width=1.5, color="k", lw=0, zorder=2
        )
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
    ax.set_title(
        f"{map_name}: {len(nmap.lane)} lanes, {len(nmap.lane_connector)} connectors "
        f"(blue lanes, orange connectors, red vehicles, green pedestrians)"
    )
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    fig.tight_layout()
    fig.savefig(out_png, dpi=130)
    plt.close(fig)
    return map_name


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="mtpp-world", description=__doc__)
    ap.add_argument("--out", required=True, help="dataroot folder to write")
    for name, default in world_defaults().items():  # one flag per world parameter
        if name in ("maps", "version", "grid"):
            continue
        flag = "--" + name.replace("_", "-")
        if isinstance(default, tuple):
            ap.add_argument(
                flag,
                type=float,
                nargs=2,
                default=list(default),
                metavar=("LOW", "HIGH"),
                help=f"{_HELP.get(name, name)} (default: {default[0]:g} {default[1]:g})",
            )
        else:
            ap.add_argument(
                flag, type=type(default), default=default, help=f"{_HELP.get(name, name)} (default: {default:g})"
            )
    ap.add_argument("--grid", type=int, nargs=2, default=[5, 4], metavar=("NX", "NY"), help="junctions along x, y")
    ap.add_argument("--maps", nargs="+", default=["boston-seaport", "singapore-onenorth"], choices=MAP_NAMES)
    ap.add_argument("--version", default="v1.0-trainval")
    ap.add_argument("--plot", default=None, help="also save a PNG of the first map with lanes and tracks")
    ap.add_argument("--force", action="store_true", help="write over a world already in --out")
    args = ap.parse_args(argv)
    params = {k: v for k, v in vars(args).items() if k not in ("out", "plot", "force")}
    params["maps"], params["grid"] = tuple(args.maps), tuple(args.grid)
    for key, default in world_defaults().items():
        if isinstance(default, tuple) and key in params:
            params[key] = tuple(params[key])
    try:
        check_world_params(params, prefix="--")
        out = Path(args.out)
        if out.exists() and not out.is_dir():
            raise MTPPError(f"--out {out}: exists and is not a folder")
        held = [p.name for p in (out / args.version, out / "maps") if p.exists()]
        if held and not args.force:
            raise MTPPError(
                f"--out {out}: already holds a world ({', '.join(held)}); pass --force to write over it, "
                "or choose another folder"
            )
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
    print(
        f"  samples       {s['agent_samples']} agent-samples (4 past + 12 future), "
        f"{s['prediction_tokens']} prediction tokens, {s['annotations']} annotations"
    )
    print(
        f"  routes        {s['turns']} turns : {s['straights']} straight (1:{s['straights'] / max(1, s['turns']):.1f})"
    )
    if args.plot:
        name = plot_world(args.out, args.plot, version=args.version)
        print(f"  plot          {args.plot} ({name})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
