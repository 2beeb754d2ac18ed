"""The package is installable: a wheel built from the checkout ships every config (conf/ as mtpp/conf/) and its
console scripts, and run from outside the checkout, with nothing but the wheel's files, `mtpp-train --cfg job`
composes and `mtpp-world --help` answers."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
BUILD_INPUTS = ("pyproject.toml", "setup.py", "MANIFEST.in", "README.md", "src", "conf")


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    """The wheel of a copy of the checkout (so the build leaves nothing in it), built without dependencies."""
    tmp = tmp_path_factory.mktemp("wheel")
    tree = tmp / "tree"
    for name in BUILD_INPUTS:
        src = ROOT / name
        if src.is_dir():
            shutil.copytree(src, tree / name, ignore=shutil.ignore_patterns("__pycache__", "*.egg-info"))
        else:
            tree.mkdir(exist_ok=True)
            shutil.copy2(src, tree / name)
    shutil.rmtree(tree / "src" / "mtpp" / "conf", ignore_errors=True)  # a copy left by an in-tree build
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            str(tree),
            "--no-deps",
            "--no-build-isolation",
            "-q",
            "-w",
            str(tmp / "dist"),
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr[-3000:]
    (found,) = (tmp / "dist").glob("mtpp-*.whl")
    return found


def test_wheel_ships_every_config_and_script(wheel):
    with zipfile.ZipFile(wheel) as z:
        names = set(z.namelist())
        configs = sorted(p.relative_to(ROOT / "conf") for p in (ROOT / "conf").rglob("*.yaml"))
        assert configs and len(configs) > 25
        for rel in configs:
            assert z.read(f"mtpp/conf/{rel.as_posix()}") == (ROOT / "conf" / rel).read_bytes(), rel
        assert "mtpp/py.typed" in names
        (entry,) = [n for n in names if n.endswith(".dist-info/entry_points.txt")]
        scripts = z.read(entry).decode()
    for name in ("mtpp-train", "mtpp-eval", "mtpp-world", "mtpp-data", "mtpp-compare", "mtpp-plot"):
        assert f"{name} = " in scripts, scripts


def test_installed_package_runs_outside_the_checkout(wheel, tmp_path):
    site = tmp_path / "site"
    with zipfile.ZipFile(wheel) as z:
        z.extractall(site)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    env = {**os.environ, "PYTHONPATH": str(site), "OMP_NUM_THREADS": "1"}  # the wheel's mtpp, not the checkout's

    def script(name: str, module: str, *args: str) -> subprocess.CompletedProcess:
        code = f"import sys; sys.argv[0] = {name!r}; from {module} import main; sys.exit(main())"
        return subprocess.run(
            [sys.executable, "-c", code, *args], cwd=elsewhere, env=env, capture_output=True, text=True, timeout=300
        )

    r = subprocess.run(
        [sys.executable, "-c", "import mtpp.cli; print(mtpp.cli.CONF_DIR)"],
        cwd=elsewhere,
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 0 and Path(r.stdout.strip()) == site / "mtpp" / "conf", (r.stdout, r.stderr[-2000:])
    r = script("mtpp-train", "mtpp.train", "--cfg", "job", "model=map", "decoding=nar")
    assert r.returncode == 0, r.stderr[-3000:]
    assert "_target_: mtpp.models.module.MTPPModule" in r.stdout and "map_encoder: map" in r.stdout
    assert "decoding: nar" in r.stdout and "_target_: mtpp.data.datamodule.MTPPDataModule" in r.stdout
    r = script("mtpp-world", "mtpp.world.cli", "--help")
    assert r.returncode == 0 and "usage: mtpp-world" in r.stdout, r.stderr[-3000:]
    assert not list(elsewhere.iterdir())  # --cfg job writes no run folder
