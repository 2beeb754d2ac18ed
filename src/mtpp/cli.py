"""Shared CLI plumbing: the conf/ location, one-line errors with exit code 2, metric tables."""
from __future__ import annotations

import json
import logging
import os
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Callable

from hydra.errors import InstantiationException

from mtpp.errors import MTPPError

CONF_DIR = str(Path(__file__).resolve().parents[2] / "conf")  # the checkout's conf/ (editable install)
HORIZONS = (1, 2, 3, 4, 5, 6)  # s

log = logging.getLogger("mtpp")


def run_guarded(fn: Callable, cfg) -> object:
    """Run fn(cfg); an MTPPError becomes one line on stderr and exit code 2 (unless debug_tracebacks)."""
    try:
        return fn(cfg)
    except (MTPPError, InstantiationException) as e:
        err: BaseException = e
        while isinstance(err, InstantiationException) and err.__cause__ is not None:
            err = err.__cause__  # Hydra wraps errors raised while it builds a source
        if not isinstance(err, MTPPError) or cfg.get("debug_tracebacks", False):
            raise
        print(f"mtpp: error: {err}", file=sys.stderr)
        sys.exit(2)


def write_json_atomic(path: Path, obj: dict) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    with os.fdopen(fd, "w") as f:
        json.dump(obj, f, indent=1, sort_keys=True)
    os.chmod(tmp, 0o644)
    os.replace(tmp, path)


def metric_table(rows: dict[str, dict[str, float]], prefix: str = "test/") -> str:
    """Markdown table: one row per method, ADE and FDE at 1-6 s as columns."""
    cols = [f"ADE_{t}s" for t in HORIZONS] + [f"FDE_{t}s" for t in HORIZONS]
    lines = ["| method | " + " | ".join(cols) + " |", "|---|" + "---|" * len(cols)]
    for name, m in rows.items():
        vals = [m.get(prefix + c, float("nan")) for c in cols]
        lines.append(f"| {name} | " + " | ".join(f"{v:.2f}" for v in vals) + " |")
    return "\n".join(lines)


def summary_table(metrics: dict[str, float], baseline_rows=()) -> str:
    """The table train.py prints after testing: MTPP, then each baseline scored on the same batches."""
    rows = {"MTPP": metrics}
    for name in baseline_rows or []:
        rows[str(name).upper()] = {k.split(f"baseline/{name}/", 1)[1]: v for k, v in metrics.items()
                                   if k.startswith(f"baseline/{name}/")}
    return metric_table(rows)


def provenance() -> dict:
    """The code a result came from: `code/commit` (git HEAD of the checkout) and `code/dirty` (tracked files
    changed since), or "unknown" outside a git checkout. Written into every metrics.json / compare.json."""
    root = Path(__file__).resolve().parents[2]

    def git(*args: str) -> str:
        return subprocess.run(["git", "-C", str(root), *args], capture_output=True, text=True, timeout=10,
                              check=True).stdout.strip()

    try:
        commit = git("rev-parse", "--short=12", "HEAD")
        dirty = bool(git("status", "--porcelain", "--untracked-files=no", "--", "src", "conf", "train.py", "eval.py"))
    except (OSError, subprocess.SubprocessError):
        return {"code/commit": "unknown", "code/dirty": False}
    return {"code/commit": commit, "code/dirty": dirty}
