"""Import the PyPI `trajectron` package (0.1.3, an unofficial copy of the Trajectron++ code) on a modern stack.

The package ships its code as a folder `trajectron/` whose modules import each other as top-level
packages (`from model.mgcvae import ...`, `from environment import ...`, `from utils import ...`), and it
was written for Python 3.6 / numpy < 1.20 / torch 1.4. `load()` makes it importable without editing it:

- puts site-packages/trajectron on sys.path (so `model`, `environment`, `utils` resolve inside it) and
  refuses to go on if one of those top-level names is already taken by another module;
- restores `collections.Sequence` / `collections.Mapping` (removed in Python 3.10; used by
  environment/data_structures.py);
- gives environment/scene_graph.py a numpy whose `np.float` still exists (removed in numpy 1.24), by
  rebinding that one module's `np` to a thin proxy rather than patching numpy itself.

Install (no pins; the package's own pins are torch 1.4, tensorflow etc. and are not needed):
    pip install --no-deps trajectron==0.1.3
    pip install -c <(echo torch==$(python -c 'import torch;print(torch.__version__.split("+")[0])')) \
        ncls dill orjson pandas "numpy<2"   # or: pip install -e ".[trajectron]"
"""

from __future__ import annotations

import collections
import collections.abc
import importlib
import importlib.util
import sys
import types
from pathlib import Path

INSTALL_HINT = (
    "install it with `pip install --no-deps trajectron==0.1.3 && "
    "pip install ncls dill orjson pandas` (keep numpy<2 and your torch; `make install` does both)"
)

# Top-level names the package's modules import each other by.
_TOP_LEVEL = ("model", "environment", "utils", "evaluation", "visualization")


class TrajectronUnavailable(ImportError):
    """The `trajectron` package (or one of its real dependencies) is missing or cannot be imported."""


class _NumpyWithFloat(types.ModuleType):
    """numpy, plus the aliases numpy 1.24 removed (np.float, np.int, np.bool), for one legacy module."""

    _ALIASES = {"float": float, "int": int, "bool": bool, "object": object}

    def __init__(self, np_module):
        super().__init__("numpy")
        self.__dict__["_np"] = np_module

    def __getattr__(self, name):
        if name in self._ALIASES and not hasattr(self._np, name):
            return self._ALIASES[name]
        return getattr(self._np, name)


_LOADED: types.SimpleNamespace | None = None


def package_dir() -> Path:
    """Folder of the installed `trajectron` package (without importing it)."""
    try:
        spec = importlib.util.find_spec("trajectron")
    except (ImportError, ValueError):  # ValueError: sys.modules["trajectron"] is None (blocked)
        spec = None
    if spec is None or not spec.submodule_search_locations:
        raise TrajectronUnavailable(f"the `trajectron` package is not installed; {INSTALL_HINT}")
    return Path(list(spec.submodule_search_locations)[0])


def available() -> bool:
    try:
        load()
    except TrajectronUnavailable:
        return False
    return True


def load() -> types.SimpleNamespace:
    """Import Trajectron++'s pieces once; returns a namespace of the classes/functions we use."""
    global _LOADED
    if _LOADED is not None:
        return _LOADED
    pkg = package_dir()
    for name in _TOP_LEVEL:
        mod = sys.modules.get(name)
        if mod is not None:
            where = Path(getattr(mod, "__file__", "") or "").resolve()
            if pkg.resolve() not in where.parents:
                raise TrajectronUnavailable(
                    f"cannot import Trajectron++: a different top-level module {name!r} is already imported "
                    f"from {where}; the trajectron package needs that name for its own {pkg / name}"
                )
    for alias in ("Sequence", "Mapping", "MutableMapping", "Iterable", "Callable"):
        if not hasattr(collections, alias):
            setattr(collections, alias, getattr(collections.abc, alias))
    if str(pkg) not in sys.path:
        sys.path.insert(0, str(pkg))
    try:
        import numpy as np

        environment = importlib.import_module("environment")
        scene_graph = importlib.import_module("environment.scene_graph")
        if not isinstance(scene_graph.np, _NumpyWithFloat):
            scene_graph.np = _NumpyWithFloat(np)
        trajectron_mod = importlib.import_module("model.trajectron")
        registrar_mod = importlib.import_module("model.model_registrar")
        dataset_mod = importlib.import_module("model.dataset")
        gmm2d = importlib.import_module("model.components.gmm2d")
        # torch >= 1.8 warns on each construction of a Distribution without arg_constraints (GMM2D, built for
        # torch 1.4, validates its own arguments); an empty dict is what the warning asks for.
        if "arg_constraints" not in vars(gmm2d.GMM2D):
            gmm2d.GMM2D.arg_constraints = {}
    except ImportError as e:  # e.g. ncls / dill / orjson / pandas missing
        raise TrajectronUnavailable(
            f"the `trajectron` package is installed at {pkg} but cannot be imported "
            f"({type(e).__name__}: {e}); {INSTALL_HINT}"
        ) from e
    _LOADED = types.SimpleNamespace(
        package_dir=pkg,
        Trajectron=trajectron_mod.Trajectron,
        ModelRegistrar=registrar_mod.ModelRegistrar,
        Environment=environment.Environment,
        Scene=environment.Scene,
        Node=environment.Node,
        DoubleHeaderNumpyArray=environment.DoubleHeaderNumpyArray,
        derivative_of=environment.derivative_of,
        GeometricMap=environment.GeometricMap,
        EnvironmentDataset=dataset_mod.EnvironmentDataset,
        collate=dataset_mod.collate,
        get_node_timestep_data=dataset_mod.get_node_timestep_data,
    )
    return _LOADED
