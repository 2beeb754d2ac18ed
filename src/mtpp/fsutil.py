"""File-system helpers shared by the cache and the world generator (which must not import mtpp.data)."""
from __future__ import annotations

import logging
import os
import shutil
from pathlib import Path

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
