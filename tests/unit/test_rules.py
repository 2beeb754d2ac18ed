"""The settings' rules are stated once (mtpp.rules): config_checks' RANGES/CHOICES gather them under keys the real
configs have, and the constructors refuse what check_config refuses, with the same message."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
from omegaconf import OmegaConf

from mtpp.config_checks import CHOICES, RANGES, check_config
from mtpp.data.lane_geometry import check_args
from mtpp.data.samples import ProcessConfig
from mtpp.errors import ConfigError
from mtpp.models.module import MTPPModule
from mtpp.models.network import NetConfig
from mtpp.rules import integer, number, one_of, positive

SRC = Path(__file__).resolve().parents[2] / "src" / "mtpp"


def test_every_rule_names_a_key_of_the_configs(compose_config):
    configs = [
        compose_config("train"),
        compose_config("train", "experiment=real"),
        compose_config("train", "data=scenarionet"),
        compose_config("train", "experiment=budget"),  # the plateau rule's keys (callbacks.early_stopping)
    ]
    missing = [
        key
        for key in [*RANGES, *CHOICES]
        if not any(OmegaConf.select(c, key, default="<absent>") != "<absent>" for c in configs)
    ]
    assert not missing, f"rules of keys no config has: {missing}"


def test_messages():
    assert integer(1).span() == "an integer >= 1" and positive().span() == "a number > 0"
    assert number(0, 180).span() == "a number in [0, 180]" and positive(180).span() == "a number in (0, 180]"
    assert number(0, 1, high_open=True).span() == "a number in [0, 1)"
    assert one_of("filter", "none", False).span() == "one of filter, none"
    with pytest.raises(ConfigError, match=re.escape("k=2.5: must be an integer >= 1")):
        integer(1).check("k", 2.5)
    integer(1).check("k", None)  # unset


@pytest.mark.parametrize(
    "key,value,message",
    [
        ("data.process.max_angle_deg", 200, "data.process.max_angle_deg=200: must be a number in [0, 180]"),
        ("data.process.spacing", 0, "data.process.spacing=0: must be a number > 0"),
        ("data.process.on_lane", "polygon", "data.process.on_lane='polygon': must be one of region, centreline"),
        ("model.alpha", 1.5, "model.alpha=1.5: must be a number in [0, 1]"),
        ("model.label_smoothing", 1.0, "model.label_smoothing=1.0: must be a number in [0, 1)"),
        ("model.d_model", 0, "model.d_model=0: must be an integer >= 1"),
        ("model.decoding", "foo", "model.decoding='foo': must be one of ar, nar"),
        ("model.prior_power", 0.0, "model.prior_power=0.0: must be a number > 0"),
    ],
)
def test_constructors_and_check_config_agree(compose_config, key, value, message):
    cfg = compose_config("train")
    OmegaConf.update(cfg, key, value)
    with pytest.raises(ConfigError) as e:
        check_config(cfg, "train")
    assert str(e.value) == message
    group, name = key.rsplit(".", 1)
    if group == "data.process":
        with pytest.raises(ValueError) as e:
            ProcessConfig(**{name: value})
    elif name in NetConfig.__dataclass_fields__:
        with pytest.raises(ValueError) as e:
            NetConfig(**{name: value})
        with pytest.raises(ValueError) as e2:
            MTPPModule(**{name: value})
        assert str(e2.value) == message
    else:
        with pytest.raises(ConfigError) as e:
            MTPPModule(**{name: value})
    assert str(e.value) == message


def test_lane_selection_takes_the_same_rules():
    args = dict(points_ahead=17, spacing=5.0, on_lane_distance=2.0, extension="geometric", successors=None)
    args.update(radius=20.0, max_join_distance=10.0)
    with pytest.raises(ConfigError, match=re.escape("max_angle_deg=200: must be a number in [0, 180]")):
        check_args(max_angle_deg=200, **args)
    check_args(max_angle_deg=30, **{**args, "points_ahead": 0})  # one point per lane is a lane selection


def test_no_range_is_restated():
    """The old inline checks (bounds written into comparisons and messages) are gone from the constructors."""
    for path in ["data/samples.py", "data/lane_geometry.py", "models/network.py", "models/module.py"]:
        text = (SRC / path).read_text()
        assert not re.search(r"must (lie|be) in \[|<= 180\.0|not 0\.0 <=|must be > 0", text), path


def test_a_constructor_setting_error_is_a_config_error_and_a_value_error():
    """ProcessConfig and NetConfig raise SettingError: the CLIs' ConfigError (one line, exit 2) and the
    ValueError Python callers caught before."""
    from mtpp.errors import SettingError

    for build in (lambda: ProcessConfig(max_angle_deg=200.0), lambda: NetConfig(decoding="xx")):
        with pytest.raises(SettingError) as e:
            build()
        assert isinstance(e.value, ConfigError) and isinstance(e.value, ValueError)


def test_check_args_refuses_every_time_though_it_checks_a_set_of_values_once():
    ok = (30.0, 17, 5.0, 2.0, "geometric", None, 50.0, 10.0)
    check_args(*ok)
    check_args(*ok)  # the cached answer
    for _ in range(2):  # a refused set raises on every call (nothing cached for it)
        with pytest.raises(ConfigError, match=r"^max_angle_deg=200.0: must be a number in \[0, 180\]$"):
            check_args(200.0, *ok[1:])
    with pytest.raises(ConfigError, match="on_lane="):  # an unhashable value is checked too
        check_args(*ok, on_lane=["region"])


def test_the_training_core_leaves_the_stages_to_the_runner(compose_config, tmp_path):
    """fit_and_test(cfg) with init_from (or pretrain) in the config, but no starting weights given, refuses:
    only mtpp.stages.train resolves them, so a 0-epoch core run cannot score untrained weights as MTPP."""
    from mtpp.fit import fit_and_test

    cfg = compose_config("train", "debug=tiny", f"paths.output_dir={tmp_path}", "init_from=some.ckpt")
    with pytest.raises(ConfigError, match="resolved by mtpp.stages.train"):
        fit_and_test(cfg)
