"""File-system helpers shared by the cache, the world generator (which must not import mtpp.data) and every file
mtpp writes whole (metrics, predictions, submissions)."""

from __future__ import annotations

import json
import logging
import os
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import IO

log = logging.getLogger(__name__)


def pid_alive(pid: int) -> bool:
    """True if a process with this pid runs (also one of another user)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def remove_stale_temporaries(root: Path, pattern: str) -> None:
    """Remove `<root>/<pattern>` folders whose name ends in `-<pid>` of a dead process (never read)."""
    for stale in Path(root).glob(pattern):
        pid = stale.name.rsplit("-", 1)[-1]
        if pid.isdigit() and int(pid) != os.getpid() and not pid_alive(int(pid)):
            log.info("removing %s, left by the dead process %s", stale, pid)
            shutil.rmtree(stale, ignore_errors=True)


def build_folder_atomically(
    final: Path,
    tmp: Path,
    build: Callable[[Path], None],
    *,
    stale: str,
    done: Callable[[Path], bool],
    error: Callable[[OSError, bool], BaseException],
) -> Path:
    """Build the folder `final` by `build(tmp)` into the empty temporary sibling `tmp`, then rename it into place,
    so a reader never sees a half-built folder (`build` writes the completion marker last).

    Before building, the temporaries of dead processes (`stale`, a glob in final's parent) and this process's
    own leftover `tmp` are removed. If `done(final)` holds once built, a parallel job finished the same folder
    first: `tmp` is dropped and `final` kept (never delete a complete folder another job may be reading); an
    incomplete `final` (an interrupted run, a stale folder) is replaced. Any error removes `tmp`; an OSError
    is raised as `error(e, preparing)` (preparing: it came before `build` started), chained to it."""
    preparing = True
    try:
        final.parent.mkdir(parents=True, exist_ok=True)
        remove_stale_temporaries(final.parent, stale)
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir()
        preparing = False
        build(tmp)
        if done(final):
            shutil.rmtree(tmp, ignore_errors=True)
            return final
        if final.exists():
            shutil.rmtree(final)
        os.replace(tmp, final)
    except OSError as e:
        shutil.rmtree(tmp, ignore_errors=True)
        raise error(e, preparing) from e
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return final


def atomic_write(path: str | os.PathLike, write: Callable[[IO], None], binary: bool = False) -> Path:
    """Write `path` through `write(file)` into a temporary file beside it, then rename: a reader never sees half
    a file. The file is created with mode 0644 (mkstemp's is 0600)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    try:
        with os.fdopen(fd, "wb" if binary else "w") as f:
            write(f)
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def write_json_atomic(path: Path, obj: dict, *, allow_nan: bool = True) -> None:
    """`obj` as indented JSON with sorted keys, written through `atomic_write` (allow_nan=False: strict JSON, a
    ValueError for NaN/inf)."""
    atomic_write(path, lambda f: json.dump(obj, f, indent=1, sort_keys=True, allow_nan=allow_nan))
