"""Every option of every config group composes with the real Hydra (train, eval and compare), passes the config
checks, and what can be built on a CPU is built: the model, the DataModule, loggers, callbacks and the Trainer
(train.build_trainer, as a run builds it); trainer=gpu|ddp are checked as composed (no GPU here). Config values out
of range are refused at composition time in one line (fault injection, tests/faults.py)."""

from __future__ import annotations

from pathlib import Path

import pytest
from faults import error
from hydra.utils import instantiate

from mtpp.cli import CONF_DIR
from mtpp.config_checks import check_config
from mtpp.errors import ConfigError

CONF = Path(CONF_DIR)
PRIMARY = ("train", "eval", "compare")  # conf/<name>.yaml
NEEDS = {
    ("data", "nuscenes"): ["data.dataroot=/data/nuscenes"],  # options whose data has no default folder
    ("data", "scenarionet"): ["data.dataroot=/data/scenarionet"],
    ("experiment", "real"): ["data.dataroot=/data/scenarionet"],
    ("experiment", "real_world_round2"): ["data.dataroot=/data/scenarionet"],
}


def options(group: str) -> list[str]:
    return sorted(p.stem for p in (CONF / group).glob("*.yaml") if not p.stem.startswith("_"))


def groups_of(config: str) -> list[str]:
    """The groups in a primary config's defaults list (paths, data, model, ...)."""
    from omegaconf import OmegaConf

    defaults = OmegaConf.load(CONF / f"{config}.yaml").defaults
    return [next(iter(d)) for d in defaults if not isinstance(d, str)]


CASES = [(config, group, option) for config in PRIMARY for group in groups_of(config) for option in options(group)]


def test_every_group_is_listed_and_has_options():
    assert set(groups_of("train")) == {p.name for p in CONF.iterdir() if p.is_dir()}  # the table of contents
    assert {"fdr", "overfit", "tiny"} <= set(options("debug")) and {"cpu", "gpu", "ddp"} <= set(options("trainer"))
    assert {"quick", "tables"} <= set(options("experiment")) and {"csv", "tensorboard"} <= set(options("logger"))
    assert len(CASES) > 40


@pytest.mark.parametrize("config,group,option", CASES, ids=[f"{c}:{g}={o}" for c, g, o in CASES])
def test_option_composes_and_builds(config, group, option, compose_config, tmp_path):
    extra = NEEDS.get((group, option), [])
    cfg = compose_config(
        config, f"{group}={option}", f"paths.output_dir={tmp_path}", f"paths.data_dir={tmp_path / 'data'}", *extra
    )
    check_config(cfg, config)
    assert cfg.paths.output_dir == str(tmp_path)
    dm = instantiate(cfg.data)  # builds no source: that happens in prepare_data
    assert dm.process.future_steps == 12 and dm.batch_size >= 1
    if config != "train":
        return
    module = instantiate(cfg.model)
    assert module.net_cfg.map_encoder == cfg.model.map_encoder and module.hparams.process is not None
    if group == "trainer" and option in ("gpu", "ddp"):  # composition only: this machine has no GPU
        want = {"gpu": ("auto", 1, None), "ddp": ("gpu", -1, "ddp")}[option]
        assert (cfg.trainer.accelerator, cfg.trainer.devices, cfg.trainer.get("strategy")) == want
        return
    from mtpp.fit import build_trainer

    trainer = build_trainer(cfg, tmp_path)
    assert trainer.max_epochs == (1 if cfg.trainer.get("fast_dev_run") else cfg.trainer.max_epochs)
    if group == "debug" and option == "fdr":
        assert trainer.fast_dev_run and not trainer.loggers and trainer.checkpoint_callback is None
    if group == "debug" and option == "overfit":
        assert trainer.overfit_batches == 4 and not dm.rotation and dm.turn_upsampling == 1
    if group == "logger":
        kind = {"csv": "CSVLogger", "tensorboard": "TensorBoardLogger"}[option]
        assert [type(lg).__name__ for lg in trainer.loggers] == [kind]
    if group == "experiment" and option == "budget":  # the stopping rule alone, on the default model
        assert trainer.val_check_interval == 100 and trainer.check_val_every_n_epoch is None
        assert [type(c).__name__ for c in trainer.callbacks].count("PlateauStopping") == 1
    elif group == "experiment":
        assert module.net_cfg.d_model == 64


# ---- config values at composition time ---------------------------------------------------------------------
@pytest.mark.parametrize(
    "override,names",
    [
        ("data.batch_size=-1", ["data.batch_size", ">= 1"]),
        ("data.turn_upsampling=0", ["data.turn_upsampling", ">= 1"]),
        ("data.process.spacing=0", ["data.process.spacing", "> 0"]),
        ("model.heads=3", ["model.heads=3", "model.d_model=32"]),
        ("model.alpha=1.5", ["model.alpha", "[0, 1]"]),
        ("world.scenes=0", ["world.scenes", "[1, 624]"]),
        ("+world.foo=1", ["world.foo", "unknown"]),
        ("trainer.max_epochs=0", ["trainer.max_epochs=0", "untrained"]),
        ("trainer.max_epochs=-1", ["trainer.max_epochs=-1", "until it is stopped", "trainer.max_steps"]),
        ("data.split.ratios=[0.5,0.5]", ["data.split.ratios", "three"]),
        ("data.process.smoothing=yes", ["data.process.smoothing", "filter"]),
        ("model.offset_bands=8", ["model.offset_bands=8", "a list of speeds"]),
        ("model.offset_bands=null", ["model.offset_bands=None", "a list of speeds"]),
    ],
)
def test_config_values_checked(tmp_path, override, names, tiny_config):
    cfg = tiny_config(tmp_path / "data", tmp_path, override)
    with pytest.raises(ConfigError) as e:
        check_config(cfg, "train")
    error(f"config value {override}", e, *names)


def test_default_configs_pass(tmp_path, tiny_config):
    for extra in (
        [],
        ["experiment=quick"],
        ["model=map"],
        ["model=none", "decoding=nar"],
        ["trainer.max_epochs=-1", "trainer.max_steps=5"],  # -1 epochs, bounded by the steps
        ["trainer.max_epochs=-1", "trainer.max_time=00:00:01:00"],  # or by the time
        ["experiment=tables_budget"],  # the shared stopping rule, on experiment=tables
    ):
        check_config(tiny_config(tmp_path / "data", tmp_path, *extra), "train")


def test_a_quoted_run_dir_is_created_unquoted(tmp_path, monkeypatch):
    """hydra.run.dir="<dir, with comma>" is checked (created) as <dir, with comma>, not as a folder whose name
    starts with a quote under the current directory."""
    from mtpp.cli import check_group_options

    monkeypatch.chdir(tmp_path)
    run = tmp_path / "run, 1"
    check_group_options("train", [f'hydra.run.dir="{run}"'])
    assert run.is_dir()
    assert [p.name for p in tmp_path.iterdir()] == ["run, 1"]


def test_a_list_of_options_of_one_group_is_checked_option_by_option(capsys):
    """experiment=[tables,budget] (Hydra's list of a group's options) passes the check when each option exists, and
    names the one that does not."""
    from mtpp.cli import check_group_options

    check_group_options("train", ["experiment=[tables,budget]"])
    with pytest.raises(SystemExit) as e:
        check_group_options("train", ["experiment=[tables,nope]"])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "experiment=nope: no such option in conf/experiment/" in err
