"""Synthetic traffic world written in the exact nuScenes on-disk format (tables + map expansion), so the
real devkit (`NuScenes`, `NuScenesMap`, `PredictHelper`) loads it. Knows nothing of mtpp.data (the table list
it writes is the one the nuScenes source checks, `mtpp.sources.nusc.TABLES`).

    generate_world(out_dir, scenes=60, seed=0) -> summary dict
    ensure_world(root, **params) -> dataroot (generated once per parameter set, atomically)
    check_world_params(params) -> None (ConfigError naming `world.<key>` and its allowed range)
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import time
from pathlib import Path

import numpy as np

from mtpp.fsutil import build_folder_atomically
from mtpp.rules import integer, number
from mtpp.world.roads import build_town
from mtpp.world.shapes import town_shapes
from mtpp.world.traffic import Behaviour, simulate_scene
from mtpp.world.writer import CANVAS, MAP_NAMES, write_maps, write_tables

__all__ = ["generate_world", "ensure_world", "world_folder", "check_world_params", "scene_names", "MAP_NAMES"]

COMPLETE_MARKER = "_COMPLETE"
GENERATOR_VERSION = 2  # part of a world's folder key: bump when the same parameters would give another world
MAX_SCENES = 624  # most scenes `scene_names` can name: 80% of them come from the 500 official train[200:]
# the allowed values of each numeric generator parameter (mtpp.rules: one message format for every setting)
WORLD_RULES = {
    "scenes": integer(1, MAX_SCENES),
    "seed": integer(0),
    "keyframes": integer(2),
    "density": number(0.0, low_open=True),  # vehicles per km: 0 would make scenes without traffic
    "missing_connectors": number(0.0, 1.0),
    "turn_ratio": number(0.0),
    "noise": number(0.0),
    "lane_change_prob": number(0.0, 1.0),
    "signalised": number(0.0, 1.0),
    "lateral_offset": number(0.0, 2.0),
    "lateral_drift": number(0.0, 2.0),
    "corner_cut": number(0.0, 3.0),
    "noise_bias": number(0.0, 2.0),
    "fixed_when_stopped": number(0.0, 1.0),
    "stationary_noise": number(0.0),
    "parked": number(0.0, 200.0),
    "parked_on_lane": number(0.0, 1.0),
    "pedestrians": number(0.0, 200.0),
    "ego_driving": number(0.0, 1.0),
}


def check_world_params(params: dict, prefix: str = "world.") -> None:
    """Raise ConfigError for an unknown key or a value outside its range (names `<prefix><key>`)."""
    from mtpp.errors import ConfigError

    known = list(world_defaults())
    for key, value in params.items():
        name = key.replace("_", "-") if prefix == "--" else key  # command-line flags have dashes
        if key not in known:
            raise ConfigError(f"{prefix}{name}: unknown world parameter; known: {', '.join(known)}")
        if key in WORLD_RULES:
            WORLD_RULES[key].check(f"{prefix}{name}", value)
    if "maps" in params:
        maps = params["maps"]
        if isinstance(maps, str) or not maps or any(m not in MAP_NAMES for m in maps):
            raise ConfigError(f"{prefix}maps={maps!r}: must be a non-empty list of {list(MAP_NAMES)}")
    for key, what, top in (
        ("speed", "desired speeds in m/s", 30),
        ("accel", "largest accelerations in m/s^2", 30),
        ("block", "block lengths in m", 400),
    ):
        v = params.get(key)
        if v is not None and (
            isinstance(v, str)
            or not hasattr(v, "__len__")
            or len(v) != 2
            or any(not isinstance(x, (int, float)) or isinstance(x, bool) for x in v)
            or not (60 if key == "block" else 0) < v[0] <= v[1] <= top
        ):
            low = 60 if key == "block" else 0
            raise ConfigError(f"{prefix}{key}={v!r}: must be [low, high] {what}, {low} < low <= high <= {top}")
    if "grid" in params:
        g = params["grid"]
        if isinstance(g, str) or len(g) != 2 or any(not isinstance(n, int) or isinstance(n, bool) or n < 2 for n in g):
            raise ConfigError(f"{prefix}grid={g!r}: must be two integers >= 2 (junctions along x and y)")


def scene_names(n: int, rng: np.random.Generator) -> list[str]:
    """n distinct real nuScenes scene names: ~80% challenge `train` (official train[200:]), ~10% challenge
    `train_val` (official train[:200]) and ~10% `val`, in shuffled order."""
    from nuscenes.utils.splits import create_splits_scenes  # the official hard-coded split lists

    splits = create_splits_scenes()
    pools = [splits["train"][200:], splits["train"][:200], splits["val"]]
    n_tv, n_val = round(0.1 * n), round(0.1 * n)
    counts = [n - n_tv - n_val, n_tv, n_val]
    if counts[0] > len(pools[0]) or n_val > len(pools[2]):
        raise ValueError(f"at most {len(pools[0]) + len(pools[1]) + len(pools[2])} scenes are possible")
    names = [str(x) for pool, c in zip(pools, counts) for x in rng.choice(pool, size=c, replace=False)]
    return [names[i] for i in rng.permutation(len(names))]


# the generator's own parameters (the traffic and annotation ones are the fields of `traffic.Behaviour`)
GENERATOR_DEFAULTS = {
    "scenes": 60,
    "seed": 0,
    "keyframes": 40,
    "missing_connectors": 0.05,
    "maps": ("boston-seaport", "singapore-onenorth"),
    "grid": (5, 4),
    "block": (115.0, 165.0),
    "version": "v1.0-trainval",
}


def world_defaults() -> dict:
    """Every world parameter with its default: the generator's, then `traffic.Behaviour`'s (one place each)."""
    return {**GENERATOR_DEFAULTS, **{f.name: f.default for f in dataclasses.fields(Behaviour)}}


def generate_world(out_dir: str | os.PathLike, **params) -> dict:
    """Write a world of `scenes` scenes of `keyframes` samples (0.5 s apart) into out_dir (the dataroot).

    params: any of `world_defaults()`. missing_connectors: fraction of lane connectors left out of the map; the
    traffic and annotation parameters (density, turn_ratio, speed, ..., ego_driving) are the fields of
    `traffic.Behaviour`, which documents each. Scenes are spread over `maps` (round robin); the other map names
    get empty but valid expansion files. Returns a summary dict.
    """
    unknown = sorted(set(params) - set(world_defaults()))
    if unknown:
        raise TypeError(f"generate_world: unknown parameter(s) {unknown}")
    p = {**world_defaults(), **params}
    scenes, seed, keyframes, maps, grid, version = (
        p[k] for k in ("scenes", "seed", "keyframes", "maps", "grid", "version")
    )
    traffic = {f.name: p[f.name] for f in dataclasses.fields(Behaviour)}
    for key in ("speed", "accel"):
        traffic[key] = (float(traffic[key][0]), float(traffic[key][1]))
    t_start = time.perf_counter()
    for m in maps:
        if m not in MAP_NAMES:
            raise ValueError(f"unknown map name {m!r}; use one of {MAP_NAMES}")
    if scenes < 1 or keyframes < 2:
        raise ValueError("need scenes >= 1 and keyframes >= 2")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    salt = f"mtpp-world-{seed}"
    towns = {}
    for mi, m in enumerate(maps):
        town = build_town(
            m,
            CANVAS[m],
            np.random.default_rng([seed, 1, mi]),
            nx=grid[0],
            ny=grid[1],
            missing_connectors=p["missing_connectors"],
            block=(float(p["block"][0]), float(p["block"][1])),
        )
        towns[m] = (town, town_shapes(town))
    write_maps(out, towns, salt)
    names = scene_names(scenes, np.random.default_rng([seed, 2]))
    behaviour = Behaviour(**traffic)
    sims = []
    for si, name in enumerate(names):
        m = maps[si % len(maps)]
        sim = simulate_scene(
            towns[m][0], np.random.default_rng([seed, 3, si]), num_keyframes=keyframes, behaviour=behaviour
        )
        sims.append((name, m, sim))
    stats = write_tables(out, version, sims, salt)
    agents = [a for _n, _m, s in sims for a in s.agents]
    conns = [p for t, _s in towns.values() for p in t.paths if p.kind == "connector"]
    turns, straights = sum(s.turns for *_x, s in sims), sum(s.straights for *_x, s in sims)
    return {
        "dataroot": str(out),
        "version": version,
        "scenes": scenes,
        "keyframes": keyframes,
        "maps": list(maps),
        "lanes": sum(len(s.chunk_prims) for _t, s in towns.values()),
        "connectors": sum(p.in_map for p in conns),
        "connectors_missing": sum(not p.in_map for p in conns),
        "vehicles": sum(a.category.startswith("vehicle.") and not a.parked for a in agents),
        "parked": sum(a.parked for a in agents),
        "pedestrians": sum(a.category.startswith("human.") for a in agents),
        "annotations": stats["annotations"],
        "agent_samples": stats["agent_samples"],
        "prediction_tokens": stats["prediction_tokens"],
        "turns": turns,
        "straights": straights,
        "seconds": round(time.perf_counter() - t_start, 2),
    }


# parameters added after generator version 2 whose defaults give that version's worlds bit for bit: they enter a
# world's key only when set to something else, so the existing worlds (and the caches built on them) keep their keys
KEY_IF_SET = {
    "block": (115.0, 165.0),
    "ego_driving": 0.0,
    "arterial_green": 0.5,
    "side_speed": 1.0,
    "curve_accel": 1.8,
    "turn_accel": 1.8,
    "approach_decel": 1.5,
}


def _params_key(params: dict) -> str:
    args = {**world_defaults(), **params}
    for k, default in KEY_IF_SET.items():
        if args[k] == default or (isinstance(default, tuple) and list(args[k]) == list(default)):
            del args[k]
    blob = json.dumps(args, sort_keys=True, default=list)
    if GENERATOR_VERSION > 1:  # version 1 worlds kept their keys
        blob += f"|generator-{GENERATOR_VERSION}"
    return hashlib.md5(blob.encode()).hexdigest()[:10]


def world_folder(root: str | os.PathLike, **params) -> Path:
    """Where `ensure_world(root, **params)` puts (or finds) the world."""
    check_world_params(params)
    return Path(root) / f"world-{_params_key(params)}"


def ensure_world(root: str | os.PathLike, **params) -> Path:
    """Dataroot `root/world-<hash of params>`, generated only if it has no `_COMPLETE` marker.

    Generation goes into a temporary sibling folder that is renamed into place after the marker is written,
    so an interrupted run never leaves a folder that looks complete; an error removes it, and the temporaries
    of dead processes are removed by the next call.
    """
    from mtpp.errors import DataError

    root = Path(root)
    final = world_folder(root, **params)
    if (final / COMPLETE_MARKER).exists():
        return final

    def error(e: OSError, _preparing: bool) -> DataError:
        return DataError(
            f"{e.filename or root}: cannot write the synthetic world ({e.strerror or e}); set "
            f"paths.data_dir to a writable folder with free space"
        )

    return build_folder_atomically(
        final,
        root / f".{final.name}.tmp-{os.getpid()}",
        lambda tmp: _generate_into(tmp, final, params),
        stale=".world-*.tmp-*",  # a killed generation's folders
        done=lambda f: (f / COMPLETE_MARKER).exists(),  # another process finished first
        error=error,
    )


def _generate_into(tmp: Path, final: Path, params: dict) -> None:
    summary = generate_world(tmp, **params)
    summary["dataroot"] = str(final)
    (tmp / COMPLETE_MARKER).write_text(json.dumps(summary, indent=1))
