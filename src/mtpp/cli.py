"""Shared CLI plumbing: the conf/ location, one-line errors with exit code 2, metric tables."""
from __future__ import annotations

import json
import logging
import os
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
