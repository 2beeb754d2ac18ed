"""File-system helpers shared by the cache, the world generator (which must not import mtpp.data) and every file
mtpp writes whole (metrics, predictions, submissions)."""

from __future__ import annotations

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
