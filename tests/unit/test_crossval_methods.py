"""The cross-validation methods of conf/crossval.yaml: their overrides and labels, the named groups, and every
method's fold command composing with the real Hydra (no training: tests/integration/test_finetune.py runs folds)."""

from __future__ import annotations

from pathlib import Path

import pytest

from mtpp.config_checks import check_config
from mtpp.crossval import GROUPS, LABELS, METHODS, compose_train, config_changes, fold_command, load_methods, main


def test_methods_as_written():
    assert METHODS["recipe"] == ["experiment=real"]
    assert METHODS["pretrained-only"] == ["experiment=real", "trainer.max_epochs=0"]
    assert METHODS["ls-factors"] == [
        "experiment=real",
        "model.offset_bands=[]",
        "callbacks.offset_scale_fit.shrink=null",
    ]
    assert METHODS["heading-pretrained-only"] == [
        "experiment=real",
        "data.process.frame=heading",
        "data.rotation=false",
        "trainer.max_epochs=0",
    ]
    assert LABELS["recipe"] == "MTPP (experiment=real)"
    assert LABELS["ls-factors"] == "recipe with one band of least-squares factors, not shrunk"
    assert set(LABELS) == set(METHODS) and len(METHODS) == 28 and len(set(LABELS.values())) == len(LABELS)
    assert GROUPS["default"] == ("recipe", "paper")
    assert GROUPS["crossval"] == ("recipe", "cv-target", "ls-factors", "classifier-only", "pretrained-only", "paper")
    assert METHODS["cv-target"] == ["experiment=real", "model.lane_prior=false"]
    assert GROUPS["seeds"] == GROUPS["crossval"][:5] and len(GROUPS["ablations"]) == 19


def test_fold_command_as_written():
    argv = fold_command("ls-factors", "REAL", "scene-0061", Path("out/ls-factors/scene-0061"), ["seed=0"])
    assert argv == [
        "python",
        "train.py",
        "experiment=real",
        "model.offset_bands=[]",
        "callbacks.offset_scale_fit.shrink=null",
        "data.dataroot=REAL",
        "data.split.kind=scenes",
        "data.split.test=[scene-0061]",
        "data.split.val=train",
        "test=true",
        "data.max_eval_samples=null",
        "trainer.check_val_every_n_epoch=5",
        "baseline_rows=[cv,ca,ctrv,kalman,lane_cv]",
        "seed=0",
        "hydra.run.dir=out/ls-factors/scene-0061",
    ]
    # a method without pre-training drops the pre-training's overrides of --extra
    paper = fold_command("paper", "REAL", "s", Path("o"), ["pretrain.overrides=[x]", "seed=1"])
    assert not any(a.startswith("pretrain.") for a in paper) and "seed=1" in paper


@pytest.mark.parametrize("method", list(METHODS))
def test_every_fold_composes(method, compose_config, tmp_path):
    """The fold's train.py overrides (all but hydra.run.dir) compose and pass the config checks train.py runs."""
    argv = fold_command(method, str(tmp_path), "scene-0061", tmp_path / method, ["seed=0"])
    assert argv[:2] == ["python", "train.py"] and argv[-1].startswith("hydra.run.dir=")
    cfg = compose_config("train", *argv[2:-1], f"paths.data_dir={tmp_path}")
    check_config(cfg, "train")
    assert cfg.data.source._target_.endswith("ScenarioNetSource")
    assert cfg.data.split.kind == "scenes" and list(cfg.data.split.test) == ["scene-0061"] and cfg.test
    assert cfg.seed == 0 and list(cfg.baseline_rows) == ["cv", "ca", "ctrv", "kalman", "lane_cv"]


def test_unknown_method_is_one_line(capsys):
    with pytest.raises(SystemExit) as e:
        main(["--methods", "recipe", "nope"])
    assert e.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err.startswith("mtpp-crossval: error: argument --methods: invalid choice: 'nope'")
    assert all(f"'{m}'" in err for m in METHODS)


def test_conf_mistakes_are_one_line(tmp_path):
    bad = tmp_path / "crossval.yaml"
    bad.write_text("methods:\n  a: {label: A}\ngroups: {}\n")
    with pytest.raises(SystemExit, match=r"method 'a' needs a label and a list of overrides"):
        load_methods(bad)
    bad.write_text("methods:\n  a: {label: A, overrides: [x=1]}\ngroups:\n  g: [a, b]\n")
    with pytest.raises(SystemExit, match=r"group 'g' names unknown methods \['b'\]"):
        load_methods(bad)


def test_a_finished_fold_is_reused_only_by_its_own_config(tmp_path):
    """A fold's .hydra/config.yaml (what Hydra saves: the composed config, unresolved) against the composed config
    of this command: the same command gives no change; --extra model.d_model=16 is named, trained value first."""
    from omegaconf import OmegaConf

    argv = fold_command("paper", "REAL", "scene-0061", tmp_path, ["debug=tiny", "seed=1"])
    (tmp_path / ".hydra").mkdir()
    OmegaConf.save(compose_train(argv[2:]), tmp_path / ".hydra" / "config.yaml")
    assert config_changes(tmp_path, argv) == []
    assert config_changes(tmp_path, [*argv, "model.d_model=16"]) == ["model.d_model: 32, now 16"]
    other = fold_command("paper", "REAL", "scene-0061", tmp_path, ["debug=tiny", "seed=2"])
    assert config_changes(tmp_path, other) == ["seed: 1, now 2"]
    changes = config_changes(tmp_path, fold_command("paper", "REAL", "scene-0061", tmp_path, ["seed=1"]))
    assert len(changes) == 4 and changes[0] == "data.batch_size: 32, now 64" and changes[-1] == "..."  # no debug=tiny
