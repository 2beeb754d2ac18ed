"""Processed-sample cache: keyed by a hash of source + processing config, written atomically.

Layout of one cache folder (`<root>/<key>/`):
    <field>.npy      one array per samples.ARRAY_FIELDS entry (loaded with mmap)
    drivable.npy     per scene: WKB bytes of the drivable-area geometry (b"" if unknown), for off-road rates
    meta.json        scene names, instance ids, map names, the config that made it
    report.json      drop counts per step
    _COMPLETE        written last; a folder without it is never read
Everything is first written into `<root>/.tmp-<key>-<pid>/` and renamed into place.
"""
from __future__ import annotations

import hashlib
import json
import logging
import os
import shutil
from collections import Counter
from multiprocessing import get_context
from pathlib import Path
from typing import Iterable

import numpy as np
import shapely
from tqdm.auto import tqdm

from mtpp import __version__
from mtpp.data.samples import ARRAY_FIELDS, ProcessConfig, process_scene
from mtpp.data.scene import Scene
from mtpp.errors import DataError

log = logging.getLogger(__name__)

PROCESSING_VERSION = 4  # bump when processing output changes for the same config
MARKER = "_COMPLETE"


def cache_key(source: dict, cfg: ProcessConfig) -> str:
    """Short stable hash of everything that determines the cache contents."""
    blob = json.dumps({"source": source, "process": cfg.to_dict(), "v": PROCESSING_VERSION}, sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def is_complete(folder: Path) -> bool:
    return (folder / MARKER).exists()


def _work(args: tuple[Scene, ProcessConfig]):
    scene, cfg = args
    arrays, instances, counts = process_scene(scene, cfg)
    wkb = shapely.to_wkb(scene.drivable) if scene.drivable is not None else b""
    return scene.name, scene.map_name, arrays, instances, counts, wkb


def build_cache(
    scenes: Iterable[Scene], cfg: ProcessConfig, folder: Path, *, source: dict, num_workers: int = 2,
    total: int | None = None,
) -> Path:
    """Process every scene (in `num_workers` processes) and write the cache folder atomically."""
    folder = Path(folder)
    if is_complete(folder):
        return folder
    folder.parent.mkdir(parents=True, exist_ok=True)
    tmp = folder.parent / f".tmp-{folder.name}-{os.getpid()}"
    for stale in folder.parent.glob(f".tmp-{folder.name}-*"):  # leftovers of killed runs (never read)
        pid = stale.name.rsplit("-", 1)[-1]
        if not (pid.isdigit() and _alive(int(pid))) or stale == tmp:
            shutil.rmtree(stale, ignore_errors=True)
    tmp.mkdir()
    parts: dict[str, list[np.ndarray]] = {k: [] for k in ARRAY_FIELDS}
    scene_names, map_names, instances, drivable = [], [], [], []
    counts: Counter = Counter()
    jobs = ((s, cfg) for s in scenes)
    if num_workers > 1:
        pool = get_context("spawn" if os.name == "nt" else "fork").Pool(num_workers)
        results = pool.imap(_work, jobs, chunksize=1)
    else:
        pool, results = None, map(_work, jobs)
    try:
        for name, map_name, arrays, insts, c, wkb in tqdm(results, total=total, desc="processing scenes", unit="scene"):
            n = len(arrays["history"])
            arrays["scene"] = np.full(n, len(scene_names), np.int32)
            arrays["instance"] = arrays["instance"] + len(instances)
            for k in ARRAY_FIELDS:
                parts[k].append(arrays[k])
            scene_names.append(name)
            map_names.append(map_name)
            instances.extend(insts)
            drivable.append(wkb)
            counts.update(c)
            counts["scenes"] += 1
    finally:
        if pool is not None:
            pool.close()
            pool.join()
    if not scene_names:
        raise DataError(f"the data source yielded no scenes ({source})")
    for k in ARRAY_FIELDS:
        np.save(tmp / f"{k}.npy", np.concatenate(parts[k]))
    np.save(tmp / "drivable.npy", np.array(drivable + [None], dtype=object)[:-1], allow_pickle=True)
    meta = {"scenes": scene_names, "maps": map_names, "instances": instances, "source": source,
            "process": cfg.to_dict(), "mtpp_version": __version__, "processing_version": PROCESSING_VERSION}
    (tmp / "meta.json").write_text(json.dumps(meta, default=str))
    (tmp / "report.json").write_text(json.dumps(dict(sorted(counts.items())), indent=1))
    (tmp / MARKER).write_text("ok\n")
    if folder.exists():  # an incomplete leftover from an interrupted run
        shutil.rmtree(folder)
    os.replace(tmp, folder)
    return folder


class SampleCache:
    """Read-only view of a complete cache folder; arrays are memory-mapped."""

    def __init__(self, folder: Path):
        self.folder = Path(folder)
        if not is_complete(self.folder):
            raise DataError(f"cache folder {self.folder} is incomplete (no {MARKER}); delete it to rebuild")
        self.meta = json.loads((self.folder / "meta.json").read_text())
        self.report = json.loads((self.folder / "report.json").read_text())
        self.arrays = {k: np.load(self.folder / f"{k}.npy", mmap_mode="r") for k in ARRAY_FIELDS}

    def __len__(self) -> int:
        return len(self.arrays["history"])

    def drivable(self, scene: int):
        """The drivable-area geometry (shapely) of scene index `scene`, or None where the source had none."""
        if not hasattr(self, "_drivable"):
            self._drivable = np.load(self.folder / "drivable.npy", allow_pickle=True)
        wkb = self._drivable[scene]
        return shapely.from_wkb(wkb) if wkb else None

    def sample_id(self, i: int) -> tuple[str, str, int]:
        """(scene name, instance id, keyframe) of row i."""
        a = self.arrays
        return self.meta["scenes"][a["scene"][i]], self.meta["instances"][a["instance"][i]], int(a["keyframe"][i])
