"""What a step of `make results` was made from: the code (a digest of the content of src/, conf/, train.py, eval.py
and pyproject.toml, so a docs-only commit changes nothing; of mtpp.report's files, only those a step depends on:
every one for the steps that run its modules, the ones other modules import for the rest), the packages, the real
data it read (the sample cache's input fingerprint), and the step records that say so (`<ROOT>/<step>/.step.json`,
written when the step ends)."""

from __future__ import annotations

import hashlib
import json
import platform
import subprocess
from importlib import metadata
from pathlib import Path

REPO = Path(__file__).resolve().parents[3]
CODE = ("src", "conf", "train.py", "eval.py", "pyproject.toml")  # what can change a step's numbers
RENDERING = "src/mtpp/report/"  # the report: only the steps that run its modules can change with it
SHARED = ("src/mtpp/report/__init__.py", "src/mtpp/report/text.py")  # its files other modules import (test_imports)
PACKAGES = ("torch", "lightning", "numpy")  # their versions are inputs too
RECORD = ".step.json"  # written (atomically) when the step succeeds
STARTED = ".step-started.json"  # written when it starts: the inputs of a run that may be interrupted


def digest(obj) -> str:
    """A short digest of a JSON-able object (keys sorted)."""
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:16]


def _git(repo: Path, *args: str) -> str | None:
    """git's stdout in `repo`, or None outside a git checkout (or without git)."""
    try:
        done = subprocess.run(["git", "-C", str(repo), *args], capture_output=True, text=True, timeout=30)
    except (OSError, subprocess.SubprocessError):
        return None
    return done.stdout if done.returncode == 0 else None


def _blob(data: bytes) -> str:
    """git's blob id of `data` (`git hash-object`), so the working tree compares with HEAD's tree."""
    return hashlib.sha1(b"blob %d\0" % len(data) + data).hexdigest()


def code_files(repo: Path = REPO) -> list[str]:
    """The files of CODE (relative paths): tracked ones and new ones git does not ignore; every file under CODE
    outside a git checkout (caches left out)."""
    listed = _git(repo, "ls-files", "-z", "--cached", "--others", "--exclude-standard", "--", *CODE)
    if listed is not None:
        return sorted(set(p for p in listed.split("\0") if p))
    found = [p for c in CODE for p in ([repo / c] if (repo / c).is_file() else sorted((repo / c).rglob("*")))]
    skip = ("__pycache__", ".egg-info")
    return [str(p.relative_to(repo)) for p in found if p.is_file() and not any(s in str(p) for s in skip)]


Scope = bool | tuple[str, ...]  # the report's files a step depends on: all (True), SHARED only (False), or these too


def in_scope(path: str, report: Scope = True) -> bool:
    """Whether file `path` of CODE counts for a step whose results depend on the report's files `report`."""
    if report is True or not path.startswith(RENDERING):
        return True
    return path in SHARED or path in (report or ())


def code_digest(repo: Path = REPO, report: Scope = True) -> str:
    """Digest of the working tree's content of CODE (a deleted tracked file counts as a change), of the report's files
    `report` only (in_scope)."""
    files = {
        p: _blob((repo / p).read_bytes()) for p in code_files(repo) if (repo / p).is_file() and in_scope(p, report)
    }
    return digest(files)


def head_code(repo: Path = REPO, report: Scope = True) -> tuple[str, str | None]:
    """(HEAD's short commit, the digest of CODE in HEAD's tree, of the report's files `report` as code_digest's),
    ("unknown", None) outside a git checkout."""
    commit = _git(repo, "rev-parse", "--short=12", "HEAD")
    tree = _git(repo, "ls-tree", "-r", "-z", "HEAD", "--", *CODE)
    if commit is None or tree is None:
        return "unknown", None
    files = {}
    for entry in filter(None, tree.split("\0")):
        info, path = entry.split("\t", 1)
        _mode, kind, blob = info.split()
        if kind == "blob" and in_scope(path, report):
            files[path] = blob
    return commit.strip(), digest(files)


def packages() -> dict[str, str]:
    """The Python version and the versions of PACKAGES (a package not installed: "none")."""
    out = {"python": platform.python_version()}
    for name in PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "none"
    return out


def data_digest(dataroot: str) -> str:
    """Digest of a ScenarioNet dataroot's files: relative path, size and content (not mtime, which changes
    whenever the folder is copied afresh, so a step's record survives a re-copied dataroot)."""
    from mtpp.sources.scenarionet import ScenarioNetSource

    base, files = ScenarioNetSource.input_files(dataroot)
    out = {}
    for f in files:
        try:
            data = f.read_bytes()
        except OSError:
            continue
        out[str(f.relative_to(base))] = [len(data), hashlib.sha256(data).hexdigest()]
    return digest(out)


def read(path: Path) -> dict | None:
    """A record (or start marker) as a dict; None if there is none or it cannot be read."""
    try:
        rec = json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return None
    return rec if isinstance(rec, dict) else None
