"""Tables from hand-made run folders: paper numbers beside ours, bold on the best cells, Trajectron++ 'not run'."""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path

import pytest
from omegaconf import OmegaConf

from mtpp.report.build import main as report_main
from mtpp.report.build import planned_key, run_missing
from mtpp.report.tables import CSV_COLUMNS

H = range(1, 7)


def fake_run(
    folder: Path,
    model: str,
    decoding: str,
    ade: list[float],
    fde: list[float],
    *,
    alpha: float = 0.5,
    rotation: bool = True,
    ups: int = 6,
    debug: str | None = None,
    baseline: float | None = None,
    seed: int | None = None,
    mse_scale: float | None = None,
    lane: dict[str, float] | None = None,
) -> Path:
    """A run folder as train.py leaves it: metrics.json, .hydra/config.yaml and .hydra/hydra.yaml."""
    (folder / ".hydra").mkdir(parents=True)
    metrics = {f"test/ADE_{t}s": a for t, a in zip(H, ade)} | {f"test/FDE_{t}s": f for t, f in zip(H, fde)}
    metrics |= {f"test/minADE_3_{t}s": a / 2 for t, a in zip(H, ade)} | {
        f"test/minFDE_3_{t}s": f / 2 for t, f in zip(H, fde)
    }
    metrics |= {"test/lane_acc": 0.9, "choice/model": model, "choice/decoding": decoding, "data/kept": 100}
    if baseline is not None:
        metrics |= {f"baseline/cv/test/{m}_{t}s": baseline * t for m in ("ADE", "FDE") for t in H}
    metrics |= {f"test/{k}": v for k, v in (lane or {}).items()}
    (folder / "metrics.json").write_text(json.dumps(metrics))
    cfg = {
        "model": {"map_encoder": model, "decoding": decoding, "alpha": alpha},
        "data": {
            "rotation": rotation,
            "turn_upsampling": ups,
            "max_train_samples": None,
            "process": {"frame": "translation", "extension": "geometric"},
        },
        "trainer": {"max_epochs": 3},
    }
    if seed is not None:
        cfg["seed"] = seed
    if mse_scale is not None:
        cfg["model"]["mse_scale"] = mse_scale
    OmegaConf.save(cfg, folder / ".hydra" / "config.yaml")
    choices = {"data": "synthetic", "model": model, "decoding": decoding, "experiment": None, "debug": debug}
    OmegaConf.save({"hydra": {"runtime": {"choices": choices}}}, folder / ".hydra" / "hydra.yaml")
    return folder


@pytest.fixture
def runs(tmp_path) -> Path:
    root = tmp_path / "outputs"
    # AR wins everywhere but at 1 s, where NAR is better
    fake_run(
        root / "ar",
        "lane",
        "ar",
        [0.30, 0.50, 0.70, 1.00, 1.40, 1.80],
        [0.40, 0.80, 1.40, 2.30, 3.30, 4.50],
        baseline=0.25,
    )
    fake_run(
        root / "ar_seed2", "lane", "ar", [0.30, 0.50, 0.70, 1.00, 1.40, 2.00], [0.40, 0.80, 1.40, 2.30, 3.30, 4.70]
    )
    fake_run(root / "nar", "lane", "nar", [0.20, 0.60, 0.90, 1.50, 2.20, 3.10], [0.30, 0.90, 2.00, 3.60, 5.90, 8.60])
    fake_run(root / "none", "none", "ar", [0.3] * 6, [0.35, 0.7, 1.6, 2.4, 3.6, 4.6])
    fake_run(root / "map", "map", "ar", [0.3] * 6, [0.36, 0.9, 1.3, 2.35, 3.5, 4.55])
    fake_run(root / "alpha", "lane", "ar", [0.3] * 6, [0.4] * 5 + [9.0], alpha=0.1)
    fake_run(root / "norot", "lane", "ar", [0.3] * 6, [0.4] * 5 + [3.0], rotation=False, ups=1)
    fake_run(root / "tiny", "lane", "ar", [5.0] * 6, [6.0] * 6, debug="tiny")
    (root / "eval").mkdir()
    (root / "eval" / "metrics.json").write_text(json.dumps({"test/ADE_1s": 9.0, "choice/method": "CV"}))  # eval.py
    return root


def section(md: str, title: str) -> list[str]:
    part = md.split(f"## {title}:", 1)[1].split("\n## ", 1)[0]
    return [line for line in part.splitlines() if line.startswith("|")]


def cells(line: str) -> list[str]:
    return [c.strip() for c in line.strip().strip("|").split("|")]


def test_tables_markdown(runs, tmp_path):
    report_main([str(runs), "--out", str(tmp_path / "rep")])
    md = (tmp_path / "rep" / "tables.md").read_text()
    t1 = section(md, "Table 1")
    # the paper's numbers and its bolding, as published
    assert cells(t1[2]) == ["paper (nuScenes)", "NAR", "**0.26**", "0.48", "0.84", "1.38", "2.10", "3.00", "–"]
    assert cells(t1[3]) == ["", "AR", "0.26", "**0.45**", "**0.69**", "**0.99**", "**1.35**", "**1.77**", "–"]
    # ours: two AR seeds averaged (ADE 6 s = 1.90), best per column bold within our group
    ours = {cells(l)[1]: cells(l) for l in t1[4:6]}
    assert cells(t1[4])[0] == "ours (synthetic, 3 ep)"
    assert ours["NAR"][2:] == ["**0.20**", "0.60", "0.90", "1.50", "2.20", "3.10", "1"]
    assert ours["AR"][2:] == ["0.30", "**0.50**", "**0.70**", "**1.00**", "**1.40**", "**1.90**", "2"]
    # a second setting (debug=tiny) is its own group with its own bold
    assert any(cells(l)[0] == "ours (synthetic, tiny, 3 ep)" for l in t1)
    # Trajectron++: the paper's row, and 'not run' for ours (never invented)
    t3 = section(md, "Table 3")
    assert cells(t3[2])[:3] == ["paper (nuScenes)", "Trajectron++", "**0.09**"]
    tpp = [cells(l) for l in t3 if "Trajectron++" in l and "paper" not in l]
    assert tpp and all(c == "not run" for row in tpp for c in row[2:8])
    # Table 5: paper ties bold twice; ours
    t5 = section(md, "Table 5")
    assert cells(t5[2])[2] == "**0.29**" and cells(t5[3])[2] == "**0.29**"
    ours5 = {cells(l)[1]: cells(l) for l in t5[5:8]}
    assert ours5["MTPP (w/o map)"][2] == "**0.35**" and ours5["MTPP (w/ map)"][4] == "**1.30**"
    assert ours5["MTPP (w/ lane)"][6] == "**3.30**" and ours5["MTPP (w/ map)"][7] == "**4.55**"
    # extras: baselines, alpha, augmentation, min-of-3
    base = section(md, "Baselines")
    assert any(cells(l)[1] == "CV" and cells(l)[2] == "**0.25**" for l in base)
    alpha = [cells(l) for l in section(md, "Alpha")[2:]]
    assert [r[1] for r in alpha] == ["alpha = 0.1, mse_scale = 1", "alpha = 0.5, mse_scale = 1"]  # no middle logged
    assert alpha[1][4] == "**4.60**" and alpha[1][-2:] == ["1", "2"]  # FDE 6 s; 2 runs without a seed: 1 seed
    aug = [cells(l)[1] for l in section(md, "Augmentation")[2:]]
    assert "rotation off, turns x1" in aug and "rotation on, turns x6" in aug
    assert "minADE_3 1s" in section(md, "Multimodal")[0]


def test_tables_csv(runs, tmp_path):
    report_main([str(runs), "--out", str(tmp_path / "rep")])
    rows = list(csv.DictReader(io.StringIO((tmp_path / "rep" / "tables.csv").read_text())))
    assert tuple(rows[0]) == CSV_COLUMNS
    nar = [r for r in rows if r["table"] == "table1" and r["group"] == "ours (synthetic, 3 ep)" and r["row"] == "NAR"]
    assert [(r["column"], r["value"], r["bold"]) for r in nar[:2]] == [
        ("ADE_1s", "0.2000", "1"),
        ("ADE_2s", "0.6000", "0"),
    ]
    paper = [r for r in rows if r["table"] == "table2" and r["group"] == "paper (nuScenes)" and r["row"] == "AR"]
    assert [r["value"] for r in paper] == ["0.3400", "0.7600", "1.3900", "2.2000", "3.2200", "4.3900"]
    tpp = [
        r for r in rows if r["table"] == "table4" and r["row"] == "Trajectron++" and r["group"] != "paper (nuScenes)"
    ]
    assert tpp and all(r["value"] == "" and r["note"] == "not run" for r in tpp)


def test_matched_trajectron_comparison(runs, tmp_path):
    cmp_dir = runs / "compare" / "x"
    (cmp_dir / ".hydra").mkdir(parents=True)
    methods = {
        name: {f"test/{m}_{t}s": v * t for m in ("ADE", "FDE") for t in H} | {"test/samples": 42.0}
        for name, v in (("Trajectron", 0.1), ("MTPP", 0.2))
    }
    (cmp_dir / "compare.json").write_text(json.dumps({"split": "test", "methods": methods}))
    OmegaConf.save({"hydra": {"runtime": {"choices": {"data": "synthetic"}}}}, cmp_dir / ".hydra" / "hydra.yaml")
    report_main([str(runs), "--out", str(tmp_path / "rep")])
    t3 = section((tmp_path / "rep" / "tables.md").read_text(), "Table 3")
    i = next(i for i, l in enumerate(t3) if "42 matched samples" in l)
    assert cells(t3[i])[:3] == ["ours (synthetic, 42 matched samples)", "Trajectron++", "**0.10**"]
    assert cells(t3[i + 1])[1:3] == ["MTPP", "0.20"]
    assert not any("not run" in l and "synthetic, 3 ep" in l for l in t3)


def _composed_run(folder, compose_config, *overrides: str) -> None:
    """A finished run folder as train.py leaves it for `overrides`: the real composed config and Hydra's choices in
    .hydra/, and a metrics.json."""
    (folder / ".hydra").mkdir(parents=True)
    cfg = compose_config("train", *overrides, hydra=True)
    OmegaConf.save(
        {"hydra": {"runtime": {"choices": OmegaConf.to_container(cfg.hydra.runtime.choices)}}},
        folder / ".hydra" / "hydra.yaml",
    )
    plain = OmegaConf.to_container(cfg, resolve=False)
    plain.pop("hydra")
    OmegaConf.save(plain, folder / ".hydra" / "config.yaml")
    (folder / "metrics.json").write_text(json.dumps({"test/ADE_1s": 1.0}))


def test_run_missing_plans_only_what_is_absent(tmp_path, compose_config):
    """A run made from the real composed config counts as present; the rest of Tables 1, 2, 5 is planned."""
    _composed_run(tmp_path / "outputs" / "lane_ar", compose_config, "experiment=quick", "model=lane", "decoding=ar")
    assert planned_key(["experiment=quick", "decoding=ar", "model=lane"])[0].experiment == "quick"
    planned = run_missing([tmp_path / "outputs"], ["decoding", "ablation"], ["experiment=quick"], dry_run=True)
    assert sorted(" ".join(sorted(p[1:])) for p in planned) == [
        "decoding=ar model=map",
        "decoding=ar model=none",
        "decoding=nar model=lane",
    ]
    assert all(p[0] == "experiment=quick" for p in planned)


def test_split_and_leaky_runs_are_never_averaged_with_honest_ones(tmp_path):
    from mtpp.report.runs import scan_runs

    root = tmp_path / "outputs"
    fake_run(root / "honest", "lane", "ar", [0.3] * 6, [0.4] * 6)
    leaky = fake_run(root / "leaky", "lane", "ar", [0.1] * 6, [0.2] * 6)
    challenge = fake_run(root / "challenge", "lane", "ar", [0.5] * 6, [0.6] * 6)
    for folder, process, split in ((leaky, {"smoothing": "track"}, None), (challenge, {}, {"kind": "challenge"})):
        cfg = OmegaConf.load(folder / ".hydra" / "config.yaml")
        cfg.data.process.update(process)
        if split:
            cfg.data.split = split
        OmegaConf.save(cfg, folder / ".hydra" / "config.yaml")
    groups = scan_runs([root])
    assert len(groups) == 3 and all(len(g.paths) == 1 for g in groups)
    labels = {g.paths[0].name: g.setting.label for g in groups}
    assert labels["honest"] == "ours (synthetic, 3 ep)"
    assert "smoothing=track LEAKS THE FUTURE" in labels["leaky"] and "split=challenge" in labels["challenge"]


def test_dry_run_writes_nothing(runs, tmp_path):
    out = tmp_path / "reports"
    report_main([str(runs), "--run-missing", "--dry-run", "--out", str(out), "--sweeps", "decoding"])
    assert not out.exists()


LANE_LABELS = {"lane_labels_0": 10.0, "lane_labels_1": 62.0, "lane_labels_2": 0.0}  # left and middle present


def sweep_run(folder: Path, fde6: float, acc: float, bacc: float, **kw) -> Path:
    lane = {"lane_acc": acc, "lane_bacc": bacc, "lane_acc_middle": 0.62} | LANE_LABELS
    run = fake_run(folder, "lane", "ar", [0.3] * 6, [0.4] * 5 + [fde6], **kw)
    metrics = json.loads((run / "metrics.json").read_text()) | {f"test/{k}": v for k, v in lane.items()}
    (run / "metrics.json").write_text(json.dumps(metrics))
    return run


def test_sweep_tables_show_the_mean_and_spread_over_seeds_and_always_middle(tmp_path):
    """Two seeds of one alpha setting: mean, ± half their range, 2 seeds; always-middle's lane accuracy as given
    (balanced: 1 / the 2 labels present); the augmentation table the same way; the CSV carries seeds and spread."""
    root = tmp_path / "outputs"
    sweep_run(root / "a01_s0", 4.0, 0.70, 0.50, alpha=0.1, seed=0)
    sweep_run(root / "a01_s1", 4.2, 0.74, 0.56, alpha=0.1, seed=1)
    sweep_run(root / "a05_m100", 5.0, 0.60, 0.40, alpha=0.5, mse_scale=100, seed=0)
    sweep_run(root / "default_s0", 4.5, 0.65, 0.45, seed=0)
    sweep_run(root / "norot_s0", 3.0, 0.80, 0.60, rotation=False, ups=1, seed=0)
    sweep_run(root / "norot_s1", 3.4, 0.84, 0.70, rotation=False, ups=1, seed=1)
    report_main([str(root), "--out", str(tmp_path / "rep")])
    md = (tmp_path / "rep" / "tables.md").read_text()
    alpha = {cells(l)[1]: cells(l)[2:] for l in section(md, "Alpha")[2:]}
    assert section(md, "Alpha")[0].endswith("| lane acc | lane bacc | seeds | runs |")
    # ADE 1s, FDE 3s, FDE 6s, minFDE_3 6s, lane acc, lane bacc, seeds, runs
    assert alpha["alpha = 0.1, mse_scale = 1"] == [
        "**0.30** ± 0.00",
        "**0.40** ± 0.00",
        "**4.10** ± 0.10",
        "**2.05** ± 0.05",
        "**0.720** ± 0.020",
        "**0.530** ± 0.030",
        "2",
        "2",
    ]
    assert alpha["alpha = 0.5, mse_scale = 100"][2:] == ["5.00", "2.50", "0.600", "0.400", "1", "1"]
    assert list(alpha)[:3] == [
        "alpha = 0.1, mse_scale = 1",
        "alpha = 0.5, mse_scale = 1",
        "alpha = 0.5, mse_scale = 100",
    ]
    assert alpha["always middle"] == ["–"] * 4 + ["0.620", "0.500", "–", "4"]
    aug = {cells(l)[1]: cells(l)[2:] for l in section(md, "Augmentation")[2:]}
    assert list(aug) == ["rotation on, turns x6", "rotation off, turns x1", "always middle"]
    assert aug["rotation off, turns x1"][2] == "**3.20** ± 0.20" and aug["rotation off, turns x1"][-2:] == ["2", "2"]
    assert aug["always middle"][4] == "0.620"
    assert "Budget of ours (synthetic, 3 ep): all training samples (data.max_train_samples), 3 epochs" in md
    assert "± half their range" in md
    rows = list(csv.DictReader(io.StringIO((tmp_path / "rep" / "tables.csv").read_text())))
    fde = next(
        r
        for r in rows
        if r["table"] == "alpha" and r["row"] == "alpha = 0.1, mse_scale = 1" and r["column"] == "FDE_6s"
    )
    assert (fde["value"], fde["spread"], fde["seeds"], fde["runs"]) == ("4.1000", "0.1000", "2", "2")
    mid = next(r for r in rows if r["table"] == "alpha" and r["row"] == "always middle" and r["column"] == "lane_acc")
    assert (mid["value"], mid["spread"]) == ("0.6200", "")


def test_run_missing_with_seeds_plans_each_seed_without_a_run(tmp_path, compose_config):
    """--seeds 0 1: a job is present only for the seeds it has a run of; a swept key in --extra replaces its axis."""
    overrides = ("experiment=tables", "model=lane", "decoding=ar", "model.alpha=0.1", "seed=0")
    _composed_run(tmp_path / "outputs" / "a01_s0", compose_config, *overrides)
    base = ["experiment=tables", "model.alpha=0.1,0.5", "model.mse_scale=1"]
    planned = run_missing([tmp_path / "outputs"], ["alpha"], base, dry_run=True, seeds=[0, 1])
    assert sorted(" ".join(sorted(p)) for p in planned) == [
        "decoding=ar experiment=tables model.alpha=0.1 model.mse_scale=1 model=lane seed=1",
        "decoding=ar experiment=tables model.alpha=0.5 model.mse_scale=1 model=lane seed=0",
        "decoding=ar experiment=tables model.alpha=0.5 model.mse_scale=1 model=lane seed=1",
    ]
    with pytest.raises(SystemExit, match="--seeds and seed="):
        run_missing([tmp_path / "outputs"], ["alpha"], [*base, "seed=3"], dry_run=True, seeds=[0, 1])
