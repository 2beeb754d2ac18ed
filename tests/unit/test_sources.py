"""The Source protocol and `mtpp-data` built from the Hydra data configs (the one-way imports between mtpp.data
and mtpp.sources: tests/unit/test_imports.py); an empty or missing data folder ends in one line for either source
(fault injection, tests/faults.py)."""

from __future__ import annotations

from collections.abc import Sized

import pytest
from faults import error

from mtpp.data.datamodule import MTPPDataModule
from mtpp.domain import Source
from mtpp.errors import DataError
from mtpp.report.summary import build_source, main
from mtpp.sources import NuScenesSource
from mtpp.sources.scenarionet import ScenarioNetSource


def test_sources_satisfy_the_protocol(tiny_world):
    source = build_source("nuscenes", str(tiny_world))  # conf/data/nuscenes.yaml, instantiated
    assert isinstance(source, NuScenesSource) and isinstance(source, Source) and isinstance(source, Sized)
    assert source.version == "v1.0-trainval"  # the config's
    names = [s.name for s in source.scenes()]
    assert len(names) == len(source) == 3 and len(set(names)) == 3
    assert not isinstance(object(), Source)


def test_mtpp_data_cli(tiny_world, capsys):
    main(["--source", "nuscenes", "--dataroot", str(tiny_world), "--max-rows", "1"])
    plain = capsys.readouterr().out
    main(["summary", "--source", "nuscenes", "--dataroot", str(tiny_world), "--max-rows", "1"])
    assert capsys.readouterr().out == plain  # `summary` is the default subcommand
    assert "... 2 more" in plain and plain.splitlines()[-1].startswith("total: 3 scenes, 120 keyframes")
    for argv, message in [
        (["--source", "scenarionet"], "data=scenarionet needs a data folder: pass --dataroot"),
        (["--source", "nuscenes", "--dataroot", "/nope"], "/nope: nuScenes dataroot does not exist"),
        (["--source", "synthetic", "world.scenes=2"], "Could not override 'world.scenes'"),
    ]:
        with pytest.raises(SystemExit) as e:
            main(argv)
        err = capsys.readouterr().err
        assert e.value.code == 2 and err.startswith("mtpp: error: ") and message in err and err.count("\n") == 1


def test_datamodule_refuses_what_is_not_a_source(tmp_path):
    dm = MTPPDataModule(source={"_target_": "builtins.dict"}, cache_dir=str(tmp_path))
    with pytest.raises(DataError, match="data.source._target_=builtins.dict: not a data source"):
        dm.prepare_data()


# ---- empty / missing folders -----------------------------------------------------------------------------
@pytest.mark.parametrize("kind", ["nuscenes", "scenarionet"])
def test_empty_and_missing_dataroot(tmp_path, kind):
    make = (lambda p: NuScenesSource(p)) if kind == "nuscenes" else (lambda p: ScenarioNetSource(p))
    with pytest.raises(DataError) as e:
        make(tmp_path)
    error(f"empty data folder ({kind})", e, str(tmp_path))
    with pytest.raises(DataError) as e:
        make(tmp_path / "does-not-exist")
    error(f"dataroot does not exist ({kind})", e, "does-not-exist")
