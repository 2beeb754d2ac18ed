"""The learning-curve file (val_curve.csv), the figure drawn from hand-made ones, and the stopping rule's
arithmetic (mtpp.callbacks.PlateauStopping: Trajectron++'s relative margin and minimum steps)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from mtpp.callbacks import PlateauStopping, read_val_curve, write_val_curve
from mtpp.errors import ConfigError, DataError
from mtpp.report import curves as C

MTPP = [
    {"step": 100, "epoch": 0.5, "wall_minutes": 1.25, "val_FDE_6s": 4.0},
    {"step": 200, "epoch": 1.0, "wall_minutes": 2.5, "val_FDE_6s": 3.1},
    {"step": 300, "epoch": 1.5, "wall_minutes": 3.75, "val_FDE_6s": 3.3},
]
TPP = "step,epoch,wall_minutes,val_FDE_6s\n100,0.25,0.5,5.5\n200,0.5,1.0,4.75\n"  # written by hand


def runs(tmp_path):
    mtpp, tpp = tmp_path / "mtpp-run", tmp_path / "tpp-run"
    write_val_curve(mtpp / "val_curve.csv", MTPP)
    (mtpp / "metrics.json").write_text(json.dumps({"choice/model": "lane", "choice/decoding": "ar"}))
    tpp.mkdir()
    (tpp / "val_curve.csv").write_text(TPP)
    (tpp / "trajectron.json").write_text("{}")
    return mtpp, tpp


def test_curve_file_round_trip(tmp_path):
    path = write_val_curve(tmp_path / "val_curve.csv", MTPP)
    assert path.read_text().splitlines()[:2] == ["step,epoch,wall_minutes,val_FDE_6s", "100,0.5,1.25,4.0"]
    assert read_val_curve(path) == MTPP


def test_figure_plots_the_files_numbers(tmp_path):
    mtpp, tpp = runs(tmp_path)
    curves = C.labelled([str(mtpp), str(tpp)], None)
    assert list(curves) == ["MTPP lane/ar (mtpp-run)", "Trajectron++ (tpp-run)"]
    drawn = C.plot_curves(curves, tmp_path / "fig" / "curves.png")
    np.testing.assert_array_equal(drawn["MTPP lane/ar (mtpp-run)"], [[1.25, 4.0], [2.5, 3.1], [3.75, 3.3]])
    np.testing.assert_array_equal(drawn["Trajectron++ (tpp-run)"], [[0.5, 5.5], [1.0, 4.75]])
    png = tmp_path / "fig" / "curves.png"
    assert png.read_bytes()[:4] == b"\x89PNG" and png.stat().st_size < 150_000


def test_cli_names_the_run_without_a_curve(tmp_path, capsys):
    mtpp, _ = runs(tmp_path)
    empty = tmp_path / "old-run"
    empty.mkdir()
    assert C.main([str(mtpp), str(empty), "--out", str(tmp_path / "c.png")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith(f"mtpp: error: {empty / 'val_curve.csv'}: no learning curve")
    assert not (tmp_path / "c.png").exists()
    assert C.main([str(mtpp), "--labels", "MTPP", "--out", str(tmp_path / "c.png")]) == 0
    assert (tmp_path / "c.png").is_file()


@pytest.mark.parametrize(
    "text, needle",
    [
        ("step,wall_minutes\n1,2\n", "not a learning curve"),
        ("step,epoch,wall_minutes,val_FDE_6s\n1,0.1,x,3\n", "not numbers"),
        ("step,epoch,wall_minutes,val_FDE_6s\n", "no validation yet"),
    ],
)
def test_bad_curve_files_are_named(tmp_path, text, needle):
    (tmp_path / "val_curve.csv").write_text(text)
    with pytest.raises(DataError, match=needle) as e:
        C.load_curve(tmp_path)
    assert str(tmp_path / "val_curve.csv") in str(e.value)


def test_labels_must_match_the_runs(tmp_path):
    mtpp, tpp = runs(tmp_path)
    with pytest.raises(DataError, match="2 runs"):
        C.labelled([str(mtpp), str(tpp)], ["one"])
    with pytest.raises(DataError, match="same label"):
        C.labelled([str(mtpp), str(tpp)], ["x", "x"])


def scores(rule: PlateauStopping, values: list[float], steps: list[int]) -> list[tuple[bool, int]]:
    """(stop, count of validations without a gain) after each value, at those optimizer steps."""
    out = []
    for v, s in zip(values, steps):
        rule._step = s
        out.append((rule._evaluate_stopping_criteria(torch.tensor(v))[0], rule.wait_count))
    return out


def test_plateau_margin_is_relative_as_trajectrons():
    rule = PlateauStopping(patience=2, min_delta=0.1)
    # 10 -> 9.5 is a 5 % gain (< 10 %): no improvement; 8.9 < 10 * 0.9 is one; then 8.1 > 8.9 * 0.9 = 8.01 is not
    assert scores(rule, [10.0, 9.5, 8.9, 8.1, 8.05], [1, 2, 3, 4, 5]) == [
        (False, 0),
        (False, 1),
        (False, 0),
        (False, 1),
        (True, 2),
    ]
    assert rule.plateaued() and rule.stopped_step == 5 and float(rule.best_score) == pytest.approx(8.9)


def test_no_plateau_stop_before_min_steps_but_the_count_runs_on():
    rule = PlateauStopping(patience=1, min_delta=0.0, min_steps=30)
    assert scores(rule, [5.0, 5.0, 5.0, 5.0], [10, 20, 25, 40]) == [(False, 0), (False, 1), (False, 2), (True, 3)]
    assert rule.stopped_step == 40 and rule.plateaued()
    rule = PlateauStopping(patience=1, min_delta=0.0, min_steps=30)
    assert scores(rule, [5.0, 5.0, 5.0], [10, 20, 30]) == [(False, 0), (False, 1), (True, 2)]  # from step 30 on
    assert rule.stopped_step == 30


@pytest.mark.parametrize(
    "kwargs, needle",
    [
        ({"patience": 0}, "patience=0: must be an integer >= 1"),
        ({"min_delta": 1.0}, r"min_delta=1.0: must be a number in \[0, 1\)"),
        ({"min_steps": -1}, "min_steps=-1"),
        ({"patience": None}, "patience=None"),
    ],
)
def test_rule_settings_are_checked(kwargs, needle):
    with pytest.raises(ConfigError, match=f"callbacks.early_stopping.{needle}"):
        PlateauStopping(**kwargs)


def test_config_check_refuses_a_bad_rule_before_training(compose_config):
    """mtpp.config_checks names the key before any data is processed (and a rule alone bounds no run)."""
    from mtpp.config_checks import check_config

    with pytest.raises(ConfigError, match="callbacks.early_stopping.min_delta=1.5"):
        check_config(compose_config("train", "experiment=budget", "callbacks.early_stopping.min_delta=1.5"), "train")
    with pytest.raises(ConfigError, match="a plateau rule alone is no bound"):
        check_config(compose_config("train", "experiment=budget", "trainer.max_time=null"), "train")
    check_config(compose_config("train", "experiment=budget"), "train")
