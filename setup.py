"""Ships the top-level conf/ inside the package (as mtpp/conf/) so that an installed mtpp-train finds its
configs outside the checkout; everything else is in pyproject.toml."""

import shutil
from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py

CONF = Path(__file__).resolve().parent / "conf"


class BuildPyWithConf(build_py):
    """build_py, plus conf/**/*.yaml copied to <build>/mtpp/conf/ (mtpp.cli.CONF_DIR looks there first)."""

    def run(self) -> None:
        super().run()
        target = Path(self.build_lib) / "mtpp" / "conf"
        shutil.rmtree(target, ignore_errors=True)
        for src in sorted(CONF.rglob("*.yaml")):
            dst = target / src.relative_to(CONF)
            dst.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dst)


setup(cmdclass={"build_py": BuildPyWithConf})
