"""`mtpp-data`: inspect a data source, built from its Hydra data config (conf/data/<name>.yaml) like training.

    mtpp-data --source scenarionet --dataroot ../shared/data/nuscenes-mini-scenarionet   # summary (default)
    mtpp-data summary --source synthetic +world.scenes=4                                   # Hydra overrides too
    mtpp-data summary --source scenarionet --dataroot DIR --process          # + the lane processing's drop counts
    mtpp-data realism default real=DIR                           # how real the default world looks (realism.py)

Subcommands are entries of `COMMANDS` (name -> (add its arguments, run it)); `summary` is the default.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Iterable

import numpy as np

from mtpp.domain import Scene, Source
from mtpp.errors import ConfigError, MTPPError

SOURCES = ("synthetic", "nuscenes", "scenarionet")  # conf/data/<name>.yaml


def add_source_arguments(p: argparse.ArgumentParser) -> None:
    """The arguments that choose a source: the data config, its dataroot, and any Hydra override."""
    p.add_argument("--source", choices=SOURCES, default="synthetic", help="the data config (conf/data/<name>.yaml)")
    p.add_argument("--dataroot", default=None, help="data.dataroot (default: the config's; synthetic: data/worlds)")
    p.add_argument("--version", default=None, help="data.source.version of a nuScenes-format source")
    p.add_argument(
        "overrides",
        nargs="*",
        default=[],
        metavar="OVERRIDE",
        help="Hydra overrides of conf/train.yaml, e.g. +world.scenes=4 paths.data_dir=/tmp/data",
    )


def build_source(
    source: str, dataroot: str | None = None, version: str | None = None, overrides: Iterable[str] = ()
) -> Source:
    """The source of `conf/data/<source>.yaml`, composed with conf/train.yaml and `overrides`, instantiated."""
    from hydra import compose, initialize_config_dir
    from hydra.errors import HydraException, InstantiationException
    from hydra.utils import instantiate
    from omegaconf import OmegaConf

    from mtpp.cli import CONF_DIR

    args = [
        f"data={source}",
        *([f"data.dataroot={dataroot}"] if dataroot else []),
        *([f"data.source.version={version}"] if version else []),
        *overrides,
    ]
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        try:
            cfg = compose("train", overrides=args)
        except HydraException as e:  # an unknown option or key: one line
            raise ConfigError(f"cannot compose the data config from {args}: {e}") from None
    if OmegaConf.is_missing(cfg.data, "dataroot"):
        raise ConfigError(f"data={source} needs a data folder: pass --dataroot")
    try:
        built = instantiate(cfg.data.source)
    except InstantiationException as e:  # Hydra wraps the source's own one-line errors
        if isinstance(e.__cause__, MTPPError):
            raise e.__cause__ from None
        raise
    if not isinstance(built, Source):
        raise ConfigError(f"data={source}: {cfg.data.source._target_} is not a data source (no scenes() method)")
    return built


def summarize(scenes: Iterable[Scene]) -> dict:
    """Per scene (name, map, keyframes, vehicles, other agents, lanes, lanes with successors), and totals."""
    rows = []
    for s in scenes:
        vehicles = [t for t in s.tracks.values() if t.is_other_vehicle]
        with_succ = sum(1 for v in s.lanes.successors.values() if v)
        rows.append(
            (s.name, s.map_name, s.num_steps, len(vehicles), len(s.tracks) - len(vehicles), len(s.lanes), with_succ)
        )
    return {
        "rows": rows,
        "scenes": len(rows),
        "keyframes": int(sum(r[2] for r in rows)),
        "vehicles": int(sum(r[3] for r in rows)),
        "lanes": int(sum(r[5] for r in rows)),
    }


def process_counts(scenes: Iterable[Scene], paper_lanes: bool = False) -> dict[str, int]:
    """The processing report's drop counts over `scenes` (no raster), with the default or paper-literal lane rules."""
    from collections import Counter

    from mtpp.data.samples import ProcessConfig, process_scene

    paper = dict(on_lane="centreline", extension_backtrack=False, unextendable_side="drop", max_join_angle_deg=180.0)
    rules = paper if paper_lanes else {}
    cfg = ProcessConfig(raster_size=0, **rules)
    total: Counter = Counter()
    for scene in scenes:
        total.update(process_scene(scene, cfg)[2])
    return dict(total)


def _summary_arguments(p: argparse.ArgumentParser) -> None:
    add_source_arguments(p)
    p.add_argument("--max-rows", type=int, default=20, help="scenes listed (the totals count all)")
    p.add_argument("--process", action="store_true", help="also run the lane processing and print its drop counts")
    p.add_argument(
        "--paper-lanes",
        action="store_true",
        help="with --process: the paper-literal lane rules (on_lane=centreline, no backtracking, "
        "drop on an unextendable side lane, no join-angle test)",
    )


def run_summary(a: argparse.Namespace) -> None:
    scenes = list(build_source(a.source, a.dataroot, a.version, a.overrides).scenes())
    summary = summarize(scenes)
    counts = process_counts(scenes, a.paper_lanes) if a.process else None
    print(f"{'scene':<14}{'map':<26}{'keyframes':>10}{'vehicles':>10}{'others':>8}{'lanes':>8}{'w/ succ':>9}")
    for r in summary["rows"][: a.max_rows]:
        print(f"{r[0]:<14}{r[1]:<26}{r[2]:>10}{r[3]:>10}{r[4]:>8}{r[5]:>8}{r[6]:>9}")
    if len(summary["rows"]) > a.max_rows:
        print(f"... {len(summary['rows']) - a.max_rows} more")
    print(
        f"total: {summary['scenes']} scenes, {summary['keyframes']} keyframes, {summary['vehicles']} vehicles, "
        f"{summary['lanes']} lanes (mean {np.mean([r[2] for r in summary['rows']] or [0]):.1f} keyframes/scene)"
    )
    if counts is not None:
        print(
            "lane processing (" + ("paper-literal lane rules" if a.paper_lanes else "default data.process") + "; "
            "moving = more than 3 m in the 6 s future):"
        )
        for k, v in sorted(counts.items()):
            print(f"  {k:<40}{v:>10,}")


def _realism_arguments(p: argparse.ArgumentParser) -> None:
    from mtpp.report.realism import add_arguments

    add_arguments(p)


def run_realism(a: argparse.Namespace) -> None:
    from mtpp.report.realism import run

    run(a)


# name -> (add the subcommand's arguments, run it); the first is the default when no name is given
COMMANDS: dict[str, tuple[Callable[[argparse.ArgumentParser], None], Callable[[argparse.Namespace], None]]] = {
    "summary": (_summary_arguments, run_summary),
    "realism": (_realism_arguments, run_realism),  # window statistics side by side (mtpp.report.realism)
}


def main(argv: list[str] | None = None) -> None:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] not in COMMANDS and argv[0] not in ("-h", "--help"):
        argv.insert(0, next(iter(COMMANDS)))
    p = argparse.ArgumentParser(
        prog="mtpp-data",
        description=__doc__.split("\n")[0],
        epilog=__doc__.split("\n", 1)[1],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sub = p.add_subparsers(dest="command", required=True)
    for name, (add_arguments, _) in COMMANDS.items():
        add_arguments(sub.add_parser(name, help=f"mtpp-data {name} --help"))
    a = p.parse_args(argv)
    try:
        COMMANDS[a.command][1](a)
    except MTPPError as e:
        from mtpp.cli import fail

        fail(str(e))


if __name__ == "__main__":
    main()
