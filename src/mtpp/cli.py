"""Shared CLI plumbing: the conf/ location, one-line errors with exit code 2, the code a result came from."""

from __future__ import annotations

import difflib
import logging
import os
import re
import shutil
import subprocess
import sys
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import NoReturn

from hydra.errors import InstantiationException

from mtpp.errors import MTPPError

# The configs: mtpp/conf/ inside an installed wheel (setup.py copies conf/ there), else the checkout's conf/.
_PACKAGE_CONF, _CHECKOUT_CONF = Path(__file__).resolve().parent / "conf", Path(__file__).resolve().parents[2] / "conf"
CONF_DIR = str(_PACKAGE_CONF if (_PACKAGE_CONF / "train.yaml").is_file() else _CHECKOUT_CONF)

log = logging.getLogger("mtpp")


def fail(message: str) -> NoReturn:
    """One line on stderr, exit code 2."""
    print(f"mtpp: error: {' '.join(str(message).split())}", file=sys.stderr)
    sys.exit(2)


def run_guarded(fn: Callable, cfg) -> object:
    """Run fn(cfg); an MTPPError, a config object Hydra cannot build, or a file-system error (not writable, disk
    full) becomes one line on stderr and exit code 2. With debug_tracebacks=true every error shows its full
    traceback (Hydra's full-error mode, instead of its one-line "set HYDRA_FULL_ERROR=1" hint). On any failure,
    a run folder that holds nothing but Hydra's own files is removed (`_remove_empty_run_dir`)."""
    if cfg.get("debug_tracebacks", False):
        os.environ["HYDRA_FULL_ERROR"] = "1"  # read by Hydra when it reports the exception we re-raise
    try:
        return fn(cfg)
    except BaseException as e:
        _remove_empty_run_dir()
        if not isinstance(e, (MTPPError, InstantiationException, OSError)):
            raise
        err: BaseException = e
        while isinstance(err, InstantiationException) and err.__cause__ is not None:
            err = err.__cause__  # Hydra wraps errors raised while it builds a source
        if cfg.get("debug_tracebacks", False):
            raise
        if isinstance(err, MTPPError):
            fail(str(err))
        if isinstance(err, OSError):
            where = err.filename or "a file"
            fail(f"{where}: {err.strerror or err} (check that the folder is writable and the disk has space)")
        if isinstance(e, InstantiationException):  # e.g. an unknown or mistyped constructor argument
            fail(f"{e} (rerun with debug_tracebacks=true for the traceback)")
        raise


def _remove_empty_run_dir() -> None:
    """After a failure: remove this job's run folder if it holds nothing but Hydra's own files (.hydra/ and the
    job's .log) and the run's lock, so failed runs leave no empty outputs/<task>/<time>/ behind. Never masks the
    run's own error."""
    try:
        from hydra.core.hydra_config import HydraConfig

        if not HydraConfig.initialized():
            return  # composed outside @hydra.main (tests): no run folder of ours
        hc = HydraConfig.get()
        run_dir = Path(hc.runtime.output_dir)
        own = {".hydra", f"{hc.job.name}.log", ".lock"}  # .lock: mtpp.rundir.lock
        if run_dir.is_dir() and all(p.name in own for p in run_dir.iterdir()):
            shutil.rmtree(run_dir)
    except Exception:  # noqa: BLE001 - cleanup is best effort
        pass


def check_group_options(config_name: str, argv: list[str] | None = None) -> None:
    """Before Hydra composes: every `group=option` override must name a file conf/<group>/<option>.yaml, and an
    explicit hydra.run.dir must be creatable; else one line and exit code 2 (Hydra's own error exits with 1)."""
    from hydra.core.override_parser.overrides_parser import OverridesParser

    args = [a for a in (sys.argv[1:] if argv is None else argv) if not a.startswith("-")]
    try:
        overrides = OverridesParser.create().parse_overrides(args)
    except Exception:  # Hydra reports malformed overrides itself
        return
    conf = Path(CONF_DIR)
    for o in overrides:
        key = o.key_or_group
        if o.is_delete() or key.startswith("hydra") or "." in key or not (conf / key).is_dir():
            if key in ("hydra.run.dir", "paths.output_dir") and not o.is_sweep_override():
                _check_creatable(key, Path(str(o.value())))  # value(): a quoted path unquoted
            continue
        if o.is_sweep_override():
            values = list(o.sweep_string_iterator())
        elif isinstance(o.value(), list):  # a list of options of one group, e.g. experiment=[tables,budget]
            values = [str(v) for v in o.value()]
        else:
            values = [o.get_value_element_as_str()]
        options = sorted(p.stem for p in (conf / key).glob("*.yaml") if not p.stem.startswith("_"))
        for v in values:
            if v != "null" and not (conf / key / f"{v}.yaml").is_file():
                fail(f"{key}={v}: no such option in conf/{key}/ ({config_name}); choose one of {', '.join(options)}")
    _check_keys(
        config_name, [o for o in overrides if not o.key_or_group.startswith("hydra") and not o.is_sweep_override()]
    )


def _check_keys(config_name: str, overrides: list) -> None:
    """Compose the config as Hydra will: an override of a key it does not have (a typo) is one line with the
    closest existing key, instead of Hydra's several lines; any other composition error is one line too."""
    from hydra import compose, initialize_config_dir
    from hydra.errors import ConfigCompositionException
    from omegaconf import OmegaConf

    try:
        with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
            compose(config_name, overrides=[o.input_line for o in overrides])
    except ConfigCompositionException as e:
        bad = re.match(r"Could not override '([^']+)'", str(e))
        if bad is None:
            fail(f"{config_name}: {e}")
        key = bad.group(1)
        groups = [
            o.input_line for o in overrides if "." not in o.key_or_group and (Path(CONF_DIR) / o.key_or_group).is_dir()
        ]
        with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
            cfg = OmegaConf.to_container(compose(config_name, overrides=groups), resolve=False)
        close = difflib.get_close_matches(
            key, _paths(cfg) + sorted(p.name for p in Path(CONF_DIR).iterdir() if p.is_dir()), n=1
        )
        hint = f"; did you mean {close[0]}?" if close else f" (add a new key with +{key}=...)"
        fail(f"{key}: no such key in the {config_name} config{hint}")


def _paths(node, prefix: str = "") -> list[str]:
    """Every dotted key path of a plain config container."""
    if not isinstance(node, dict):
        return []
    return [q for k, v in node.items() for q in [f"{prefix}{k}", *_paths(v, f"{prefix}{k}.")]]


def _check_creatable(key: str, folder: Path) -> None:
    """Create the run folder now (Hydra would, with a traceback on failure) and check it takes a file."""
    try:
        folder.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(dir=folder, prefix=".write-test-")
        os.close(fd)
        os.unlink(probe)
    except OSError as e:
        fail(f"{key}={folder}: cannot create or write the folder ({e.strerror or e}: {e.filename or folder})")


def provenance() -> dict:
    """The code a result came from: `code/commit` (git HEAD of the checkout) and `code/dirty` (tracked files
    changed since), or "unknown" outside a git checkout. Written into every metrics.json / compare.json."""
    root = Path(__file__).resolve().parents[2]

    def git(*args: str) -> str:
        return subprocess.run(
            ["git", "-C", str(root), *args], capture_output=True, text=True, timeout=10, check=True
        ).stdout.strip()

    try:
        commit = git("rev-parse", "--short=12", "HEAD")
        dirty = bool(git("status", "--porcelain", "--untracked-files=no", "--", "src", "conf", "train.py", "eval.py"))
    except (OSError, subprocess.SubprocessError):
        return {"code/commit": "unknown", "code/dirty": False}
    return {"code/commit": commit, "code/dirty": dirty}
