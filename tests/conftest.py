"""Shared fixtures: one tiny synthetic nuScenes-format world per test session (and private copies of it to break,
for the fault-injection cases: tests/faults.py)."""

import shutil
from pathlib import Path

import pytest

TINY_WORLD = dict(scenes=3, seed=1, grid=(4, 3), missing_connectors=0.1)


@pytest.fixture(scope="session")
def tiny_world(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Dataroot of a 3-scene world on boston-seaport and singapore-onenorth (v1.0-trainval)."""
    from mtpp.world import ensure_world

    return ensure_world(tmp_path_factory.mktemp("worlds"), **TINY_WORLD)


@pytest.fixture
def world(tiny_world: Path, tmp_path: Path) -> Path:
    """A private copy of the 3-scene tiny world, to break."""
    return Path(shutil.copytree(tiny_world, tmp_path / "world"))


@pytest.fixture(scope="session")
def tiny_datamodule(tiny_world: Path):
    """`tiny_datamodule(cache_dir, **kwargs)`: an MTPPDataModule over the tiny world (devkit source, one process),
    prepared and set up; kwargs are its other arguments (process, eval_batch_size, ...)."""
    from mtpp.data.datamodule import MTPPDataModule

    def make(cache_dir: Path, **kwargs):
        source = {"_target_": "mtpp.sources.NuScenesSource", "dataroot": str(tiny_world), "version": "v1.0-trainval"}
        dm = MTPPDataModule(source=source, cache_dir=str(cache_dir), process_workers=1, **kwargs)
        dm.prepare_data()
        dm.setup()
        return dm

    return make


@pytest.fixture(scope="session")
def compose_config():
    """`compose_config(config="train", *overrides, hydra=False)`: the real conf/ composed by the real Hydra, as
    the entry points compose it (`hydra=True` keeps the `hydra:` node, e.g. its sweeper params)."""
    from hydra import compose, initialize_config_dir

    from mtpp.cli import CONF_DIR

    def compose_config(config: str = "train", *overrides: str, hydra: bool = False):
        with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
            return compose(config, overrides=list(overrides), return_hydra_config=hydra)

    return compose_config


@pytest.fixture(scope="session")
def tiny_config(compose_config):
    """`tiny_config(data_dir, out_dir, *overrides, config="train")`: `debug=tiny logger=csv` with the data and
    output folders set, for real training and evaluation runs in seconds."""

    def tiny_config(data_dir: Path, out_dir: Path, *overrides: str, config: str = "train"):
        return compose_config(
            config, f"paths.data_dir={data_dir}", f"paths.output_dir={out_dir}", "debug=tiny", "logger=csv", *overrides
        )

    return tiny_config


# MTPPModule sizes of a few thousand parameters, for tests that need a real model in milliseconds
# (`from conftest import TINY_MODEL`)
TINY_MODEL = dict(
    d_model=16,
    encoder_layers=1,
    decoder_layers=1,
    heads=2,
    ff_dim=32,
    fusion_dim=32,
    map_dim=8,
    classifier_dim=16,
    generator_dim=16,
)
