"""A run folder: one training at a time (`lock`), checkpoints that name the data they were trained on and resolve
inside the folder they are resumed in (`RunCheckpoints`), and a run's wall time over its resumes (`run_seconds`)."""

from __future__ import annotations

import hashlib
import json
import logging
import os
from contextlib import contextmanager
from pathlib import Path

import lightning as L
import numpy as np

from mtpp.errors import ConfigError

try:
    import fcntl
except ImportError:  # not POSIX: no lock
    fcntl = None

LOCK = ".lock"  # holds the pid of the process writing into the folder; flock-ed while it runs
DATA_KEY = "mtpp_data"  # the checkpoint's entry naming the data it was trained on (data_identity)
log = logging.getLogger("mtpp.rundir")
_HELD: dict[str, int] = {}  # folder -> fd of the locks this process holds (until it exits)


def lock(folder: Path) -> None:
    """Hold `<folder>/.lock` until this process exits or calls `release` (the kernel releases it, even on SIGKILL); a
    folder another live process holds is a one-line ConfigError naming it and that process."""
    folder = Path(folder).resolve()
    if fcntl is None or str(folder) in _HELD:
        return
    folder.mkdir(parents=True, exist_ok=True)
    fd = os.open(folder / LOCK, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        pid = os.read(fd, 32).decode().strip() or "?"
        os.close(fd)
        raise ConfigError(
            f"{folder} is in use by another run (pid {pid}); wait for it to end, or use another folder"
        ) from None
    os.ftruncate(fd, 0)
    os.write(fd, f"{os.getpid()}\n".encode())
    _HELD[str(folder)] = fd


def is_held(folder: Path) -> bool:
    """Whether this process holds `<folder>/.lock`."""
    return str(Path(folder).resolve()) in _HELD


def release(folder: Path) -> None:
    """Let go of `<folder>/.lock` if this process holds it (`lock`)."""
    fd = _HELD.pop(str(Path(folder).resolve()), None)
    if fd is not None:
        os.close(fd)  # closing the descriptor releases its flock


@contextmanager
def waiting_lock(folder: Path):
    """Hold `<folder>/.lock` for the `with` block, waiting while another process holds it (parallel crossval folds
    that share one cached pre-training: the first trains it, the others wait and reuse it)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    if fcntl is None:
        yield
        return
    with open(folder / LOCK, "a+") as f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            log.info("%s is in use by another process: waiting for it", folder)
            fcntl.flock(f, fcntl.LOCK_EX)
        f.truncate(0)
        f.write(f"{os.getpid()}\n")
        f.flush()
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def holder(folder: Path) -> int | None:
    """The pid of the live process that holds `<folder>/.lock`, or None."""
    path = Path(folder) / LOCK
    if fcntl is None or not path.is_file():
        return None
    with open(path, "r+") as f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            return int(f.read().strip() or 0) or None
        fcntl.flock(f, fcntl.LOCK_UN)
    return None


def holds_run(folder: Path) -> bool:
    """Whether a training already wrote into `folder` (its Hydra config, checkpoints or metrics)."""
    return any((Path(folder) / p).exists() for p in (".hydra/config.yaml", "checkpoints", "metrics.json"))


def data_identity(dm) -> dict | None:
    """What a checkpoint was trained on: the cache folder, the split sizes and a digest of the samples (scene
    names, processing, histories, futures, origins) and of each split's rows; None without a sample cache."""
    cache = getattr(dm, "cache", None)
    if cache is None:
        return None
    h = hashlib.md5(json.dumps([cache.meta.get("scenes"), cache.meta.get("process")], default=str).encode())
    for k in ("history", "future", "origin"):
        h.update(np.ascontiguousarray(cache.arrays[k]).data)
    for split, rows in sorted(dm.rows.items()):
        h.update(split.encode() + np.asarray(rows, np.int64).tobytes())
    return {"digest": h.hexdigest()[:12], "cache": Path(dm.cache_folder).name, "samples": dm.split_sizes()}


def check_same_data(ckpt: dict, path: str, data: dict | None) -> None:
    """A resume continues on the data its checkpoint was trained on: other data is a one-line ConfigError naming
    both (a checkpoint written before checkpoints named their data is not checked)."""
    theirs = ckpt.get(DATA_KEY)
    if not theirs or not data or theirs.get("digest") == data["digest"]:
        return

    def text(d: dict) -> str:
        return f"data {d.get('digest')} (cache {d.get('cache')}, samples {d.get('samples')})"

    raise ConfigError(
        f"ckpt_path={path}: the checkpoint was trained on {text(theirs)}, this run has {text(data)}; a resume "
        f"continues on the same data: restore it, or start a new run (init_from=<ckpt> to fine-tune)"
    )


class RunCheckpoints(L.Callback):
    """Writes `data` (data_identity) into every checkpoint. On a resume from a checkpoint inside this run folder's
    checkpoints/ (the run's own, in a copied or moved folder), the ModelCheckpoint states it restores (best,
    last, top-k paths) are moved from the folder they were written in to this one."""

    def __init__(self, data: dict | None, resumed: str | None = None) -> None:
        self.data, self.resumed = data, resumed

    def on_save_checkpoint(self, trainer: L.Trainer, pl_module: L.LightningModule, checkpoint: dict) -> None:
        if self.data is not None:
            checkpoint[DATA_KEY] = self.data

    def on_load_checkpoint(self, trainer: L.Trainer, pl_module: L.LightningModule, checkpoint: dict) -> None:
        """Runs before the callbacks' load_state_dict, so they restore the moved paths."""
        own = {cb.state_key: cb for cb in trainer.checkpoint_callbacks}
        for key, state in (checkpoint.get("callbacks") or {}).items():
            cb = own.get(key)
            if cb is None or not cb.dirpath or not isinstance(state.get("dirpath"), str) or not self.resumed:
                continue
            old, new = state["dirpath"], str(cb.dirpath)
            if old == new or Path(self.resumed).resolve().parent != Path(new).resolve():
                continue
            for k in ("best_model_path", "kth_best_model_path", "last_model_path"):
                if k in state:
                    state[k] = _moved(state[k], old, new)
            if isinstance(state.get("best_k_models"), dict):
                state["best_k_models"] = {_moved(p, old, new): v for p, v in state["best_k_models"].items()}
            state["dirpath"] = new


def _moved(path, old: str, new: str):
    """`path` inside folder `old`, moved to the same place in `new` (anything else as it is)."""
    return new + path[len(old) :] if isinstance(path, str) and path.startswith(old + os.sep) else path


def run_seconds(out_dir: Path, resumed: bool, seconds: float) -> float:
    """metrics.json's run/seconds: this process's `seconds`, plus, on a resume, the run/seconds of the
    metrics.json it replaces (so a resumed run reports the time of all its parts that wrote one)."""
    before = 0.0
    if resumed:
        try:
            before = float(json.loads((Path(out_dir) / "metrics.json").read_text()).get("run/seconds") or 0.0)
        except (OSError, ValueError, TypeError, AttributeError):
            before = 0.0
    return round(before + seconds, 1)
