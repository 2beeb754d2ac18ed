"""Processed-sample cache: keyed by a hash of source + processing config, written atomically.

Layout of one cache folder (`<root>/<key>/`):
    <field>.npy      one array per samples.ARRAY_FIELDS entry (loaded with mmap)
    drivable.npy     per scene: WKB bytes of the drivable-area geometry (b"" if unknown), for off-road rates
    meta.json        scene names, instance ids, map names, the config that made it, the input fingerprint
    report.json      drop counts per step (plus the sources' repairs: timeline gaps, invalid headings)
    _COMPLETE        written last; a folder without it is never read
Everything is first written into `<root>/.tmp-<key>-<pid>/` and renamed into place; an error removes it, and
the temporaries of dead processes are removed by the next build. The arrays are written scene by scene as the
scenes are processed (`_RowStream`), so the writer's memory does not grow with the dataset.

The key covers the configs; the input files are covered by a fingerprint (`input_fingerprint`: every input
file's relative path, size and modification time) stored in meta.json and compared before a cache is reused:
a deleted, added, emptied or rewritten file makes the cache stale, and it is rebuilt.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import shutil
from collections import Counter
from collections.abc import Iterable
from multiprocessing import get_context
from pathlib import Path

import numpy as np
import shapely
from tqdm.auto import tqdm

from mtpp._version import __version__
from mtpp.data.samples import ARRAY_FIELDS, ProcessConfig, process_scene
from mtpp.domain import Scene
from mtpp.errors import DataError
from mtpp.fsutil import build_folder_atomically

log = logging.getLogger(__name__)

PROCESSING_VERSION = 6  # bump when processing output changes for the same config (6: moving counts, lane region)
MARKER = "_COMPLETE"


def input_fingerprint(source: dict) -> dict[str, list[int]] | None:
    """{relative path: [size B, mtime ns]} of the files the source config reads, or None when the source does
    not say (its `_target_` has no `input_files(**kwargs) -> (base folder, files)`)."""
    from hydra.utils import get_object

    try:
        target = get_object(source["_target_"])
    except Exception:  # an unknown target fails later, where it is instantiated
        return None
    lister = getattr(target, "input_files", None)
    if lister is None:
        return None
    listed = lister(**{k: v for k, v in source.items() if not k.startswith("_")})
    if listed is None:
        return None
    base, files = listed
    out = {}
    for f in sorted(files):
        try:
            st = f.stat()
        except OSError:
            continue
        out[str(f.relative_to(base))] = [int(st.st_size), int(st.st_mtime_ns)]
    return out


def stale_reason(folder: Path, inputs: dict[str, list[int]] | None) -> str | None:
    """Why the complete cache `folder` does not match the current input files (None if it does)."""
    if inputs is None:
        return None
    try:
        built = json.loads((folder / "meta.json").read_text()).get("inputs")
    except (OSError, ValueError) as e:
        return f"its meta.json cannot be read ({e})"
    if built is None:
        return "it has no input fingerprint (built by an older mtpp)"
    gone = sorted(set(built) - set(inputs))
    new = sorted(set(inputs) - set(built))
    changed = sorted(f for f in set(built) & set(inputs) if built[f] != inputs[f])
    if not (gone or new or changed):
        return None
    parts = [
        f"{len(v)} {what} (e.g. {v[0]})" for what, v in (("deleted", gone), ("added", new), ("changed", changed)) if v
    ]
    return "input files changed since it was built: " + ", ".join(parts)


def cache_key(source: dict, cfg: ProcessConfig) -> str:
    """Short stable hash of everything that determines the cache contents."""
    blob = json.dumps(
        {"source": source, "process": cfg.to_dict(), "v": PROCESSING_VERSION}, sort_keys=True, default=str
    )
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def is_complete(folder: Path) -> bool:
    return (folder / MARKER).exists()


def _work(args: tuple[Scene, ProcessConfig]):
    scene, cfg = args
    arrays, instances, counts = process_scene(scene, cfg)
    counts.update({k: v for k, v in scene.counts.items() if v})  # the source's repairs (gaps, headings)
    wkb = shapely.to_wkb(scene.drivable) if scene.drivable is not None else b""
    return scene.name, scene.map_name, arrays, instances, counts, wkb


def build_cache(
    scenes: Iterable[Scene],
    cfg: ProcessConfig,
    folder: Path,
    *,
    source: dict,
    num_workers: int = 2,
    total: int | None = None,
    inputs: dict[str, list[int]] | None = None,
    force: bool = False,
) -> Path:
    """Process every scene (in `num_workers` processes) and write the cache folder atomically. `inputs` (the
    input fingerprint) goes into meta.json; `force` rebuilds a complete folder (stale inputs)."""
    folder = Path(folder)
    if is_complete(folder) and not force:
        return folder

    def error(e: OSError, preparing: bool) -> DataError:
        if preparing:
            return DataError(
                f"{e.filename or folder.parent}: cannot write the cache ({e.strerror or e}); "
                f"set paths.cache_dir to a writable folder"
            )
        return DataError(
            f"{e.filename or tmp}: cannot write the cache ({e.strerror or e}); free disk space or "
            f"set paths.cache_dir to a writable folder"
        )

    tmp = folder.parent / f".tmp-{folder.name}-{os.getpid()}"
    return build_folder_atomically(
        folder,
        tmp,
        lambda into: _build_into(into, scenes, cfg, source=source, num_workers=num_workers, total=total, inputs=inputs),
        stale=".tmp-*-*",
        done=lambda f: is_complete(f) and not force,  # a parallel job (sweep launcher) finished the same cache first
        error=error,
    )


def _build_into(
    tmp: Path,
    scenes: Iterable[Scene],
    cfg: ProcessConfig,
    *,
    source: dict,
    num_workers: int,
    total: int | None,
    inputs: dict | None,
) -> None:
    arrays_out = {k: _RowStream(tmp / f"{k}.npy") for k in ARRAY_FIELDS}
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
                arrays_out[k].append(arrays[k])
            scene_names.append(name)
            map_names.append(map_name)
            instances.extend(insts)
            drivable.append(wkb)
            counts.update(c)
            counts["scenes"] += 1
    finally:
        if pool is not None:
            pool.terminate()  # on an error, do not wait for the other scenes
            pool.join()
        for stream in arrays_out.values():
            stream.close()
    if not scene_names:
        raise DataError(f"the data source yielded no scenes ({source})")
    for stream in arrays_out.values():
        stream.finish()
    np.save(tmp / "drivable.npy", np.array(drivable + [None], dtype=object)[:-1], allow_pickle=True)
    meta = {
        "scenes": scene_names,
        "maps": map_names,
        "instances": instances,
        "source": source,
        "process": cfg.to_dict(),
        "mtpp_version": __version__,
        "processing_version": PROCESSING_VERSION,
    }
    if inputs is not None:
        meta["inputs"] = inputs
    (tmp / "meta.json").write_text(json.dumps(meta, default=str))
    (tmp / "report.json").write_text(json.dumps(dict(sorted(counts.items())), indent=1))
    (tmp / MARKER).write_text("ok\n")


class _RowStream:
    """One cache array written scene by scene, so memory does not grow with the dataset: each scene's rows are
    appended to `<name>.rows` as they come, and `finish` writes `<name>.npy` (its header needs the final row count)
    followed by those bytes. The file is byte for byte what `np.save(path, np.concatenate(scene arrays))` writes;
    every scene's array must have the dtype and row shape of the first (process_scene gives fixed ones)."""

    def __init__(self, path: Path):
        self.path, self.part = path, path.with_suffix(".rows")
        self.rows = open(self.part, "wb")
        self.empty: np.ndarray | None = None  # (0, *row shape) of the first scene's dtype
        self.n = 0

    def append(self, a: np.ndarray) -> None:
        if self.empty is None:
            self.empty = np.empty((0, *a.shape[1:]), a.dtype)
        elif a.dtype != self.empty.dtype or a.shape[1:] != self.empty.shape[1:]:
            raise ValueError(
                f"{self.path.name}: a scene's array is {a.dtype} {a.shape[1:]}, the first was "
                f"{self.empty.dtype} {self.empty.shape[1:]}"
            )
        self.rows.write(np.ascontiguousarray(a).tobytes())
        self.n += len(a)

    def close(self) -> None:
        """Close the rows file (idempotent; after an error the folder is removed with it)."""
        self.rows.close()

    def finish(self) -> None:
        self.close()
        header = np.lib.format.header_data_from_array_1_0(self.empty)
        header["shape"] = (self.n, *self.empty.shape[1:])
        with open(self.path, "wb") as out, open(self.part, "rb") as rows:
            np.lib.format.write_array_header_1_0(out, header)  # np.save's header (version 1.0 fits every shape here)
            shutil.copyfileobj(rows, out, 16 << 20)
        self.part.unlink()


class SampleCache:
    """Read-only view of a complete cache folder; arrays are memory-mapped."""

    def __init__(self, folder: Path):
        self.folder = Path(folder)
        if not is_complete(self.folder):
            raise DataError(f"cache folder {self.folder} is incomplete (no {MARKER}); delete it to rebuild")
        self.meta = self._json("meta.json")
        self.report = self._json("report.json")
        self.arrays = {k: self._array(f"{k}.npy") for k in ARRAY_FIELDS}
        n = len(self.arrays["history"])
        for k, a in self.arrays.items():
            if len(a) != n:
                raise DataError(
                    f"{self.folder / (k + '.npy')}: {len(a)} rows, history.npy {n}; the cache is "
                    f"corrupt, delete {self.folder} to rebuild"
                )
        if n and int(np.max(self.arrays["scene"])) >= len(self.meta.get("scenes", [])):
            raise DataError(
                f"{self.folder / 'meta.json'}: fewer scenes than scene.npy refers to; the cache is "
                f"corrupt, delete {self.folder} to rebuild"
            )

    def _json(self, name: str) -> dict:
        try:
            return json.loads((self.folder / name).read_text())
        except (OSError, ValueError) as e:
            raise DataError(
                f"{self.folder / name}: cannot read the cache ({e}); delete {self.folder} to rebuild"
            ) from e

    def _array(self, name: str, **kw) -> np.ndarray:
        try:
            return np.load(self.folder / name, mmap_mode=None if kw else "r", **kw)
        except (OSError, ValueError, EOFError) as e:
            raise DataError(
                f"{self.folder / name}: truncated or corrupt cache array ({e}); delete {self.folder} to rebuild"
            ) from e

    def __len__(self) -> int:
        return len(self.arrays["history"])

    def drivable(self, scene: int):
        """The drivable-area geometry (shapely) of scene index `scene`, or None where the source had none."""
        if not hasattr(self, "_drivable"):
            self._drivable = self._array("drivable.npy", allow_pickle=True)
        wkb = self._drivable[scene]
        return shapely.from_wkb(wkb) if wkb else None

    def sample_id(self, i: int) -> tuple[str, str, int]:
        """(scene name, instance id, keyframe) of row i."""
        a = self.arrays
        return self.meta["scenes"][a["scene"][i]], self.meta["instances"][a["instance"][i]], int(a["keyframe"][i])
