"""mtpp.ensemble on two seeds' tiny leave-one-scene-out folds: each seed's row is exactly its own crossval table (the
same samples, metrics and raw targets), the ensemble of two copies of one seed is that seed, and mistakes in the
runs given are one-line errors."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from faults import cli_error, scenarionet_dir

ROOT = Path(__file__).resolve().parents[2]
KEYS = [f"{k}_{t}s" for k in ("ADE", "FDE") for t in (1, 3, 6)]


@pytest.fixture(scope="module")
def seeds(tmp_path_factory) -> tuple[Path, list[Path]]:
    base = tmp_path_factory.mktemp("ensemble")
    scenes = scenarionet_dir(base, 3, name="scene")
    outs = []
    for seed in (0, 1):
        out = base / f"seed{seed}"
        argv = [sys.executable, "-m", "mtpp.crossval", "--dataroot", str(scenes), "--out", str(out)]
        argv += ["--methods", "paper", "--extra", "debug=tiny", "logger=csv", f"seed={seed}"]
        argv += [f"paths.data_dir={base / 'data'}"]
        r = subprocess.run(argv, cwd=ROOT, capture_output=True, text=True, timeout=600)
        assert r.returncode == 0, r.stderr[-3000:]
        outs.append(out)
    return base, outs


def ensemble(*argv: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "mtpp.ensemble", "--method", "paper", *argv],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=600,
    )


def test_seed_rows_are_their_crossval_and_a_copy_ensembles_to_itself(seeds, tmp_path):
    base, (s0, s1) = seeds
    r = ensemble("--runs", str(s0), str(s1), "--out", str(tmp_path / "e"))
    assert r.returncode == 0, r.stderr[-3000:]
    got = json.loads((tmp_path / "e" / "ensemble.json").read_text())
    assert got["samples"] == 75 and sorted(got["folds"]) == ["scene-0", "scene-1", "scene-2"]
    for i, run in enumerate((s0, s1)):
        table = json.loads((run / "crossval.json").read_text())["methods"]["paper"]
        for k in KEYS:
            assert got["rows"][f"seed {i}"][k] == pytest.approx(table["MTPP"][k], rel=1e-6), (i, k)
            assert got["rows"]["CV"][k] == pytest.approx(table["CV"][k], rel=1e-6), k
    assert got["rows"]["ensemble"]["FDE_6s"] != pytest.approx(got["rows"]["seed 0"]["FDE_6s"], rel=1e-6)
    assert got["cost_seconds"]["folds"] > 0
    copy = base / "seed0-copy"
    if not copy.exists():
        shutil.copytree(s0, copy)
    same = ensemble("--runs", str(s0), str(copy), "--out", str(tmp_path / "same"))
    assert same.returncode == 0, same.stderr[-3000:]
    rows = json.loads((tmp_path / "same" / "ensemble.json").read_text())["rows"]
    for k in KEYS:
        assert rows["ensemble"][k] == pytest.approx(rows["seed 0"][k], rel=1e-6), k


def test_runs_that_cannot_form_an_ensemble_are_one_line(seeds, tmp_path):
    _base, (s0, s1) = seeds
    cli_error("one run twice", ensemble("--runs", str(s0), str(s0)), "names", "twice")
    cli_error("one run", ensemble("--runs", str(s0)), "at least 2 seeds (--runs; one with --predictions)")
    cli_error("not a crossval", ensemble("--runs", str(s0), str(tmp_path)), "crossval.json: not found")
    cli_error("another method", ensemble("--runs", str(s0), str(s1), "--method", "recipe"), "no folds of method")


def test_one_seeds_folds_as_one_predictions_file_score_as_its_crossval(seeds, tmp_path):
    """--predictions with one seed: its folds' test samples in one predictions.npz, which mtpp.compare scores on
    the real scenes (all as test) exactly as the crossval pooled them (the same samples, raw targets)."""
    base, (s0, _s1) = seeds
    pred = tmp_path / "loso.npz"
    r = ensemble("--runs", str(s0), "--predictions", str(pred))
    assert r.returncode == 0, r.stderr[-3000:]
    scenes = base / "sn"  # the fixture's scenarionet_dir
    argv = [sys.executable, "-m", "mtpp.compare", "data=scenarionet", f"data.dataroot={scenes}"]
    argv += ["data.split.ratios=[0,0,1]", "debug=tiny", f"paths.data_dir={base / 'data'}", "baselines=[cv]"]
    argv += [f"predictions={{LOSO: {pred}}}", f"hydra.run.dir={tmp_path / 'cmp'}"]
    c = subprocess.run(argv, cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert c.returncode == 0, c.stderr[-3000:]
    got = json.loads((tmp_path / "cmp" / "compare.json").read_text())["methods"]
    table = json.loads((s0 / "crossval.json").read_text())["methods"]["paper"]
    assert got["LOSO"]["test/samples"] == 75
    for k in KEYS:
        assert got["LOSO"][f"test/{k}"] == pytest.approx(table["MTPP"][k], rel=1e-5), k
        assert got["CV"][f"test/{k}"] == pytest.approx(table["CV"][k], rel=1e-5), k
