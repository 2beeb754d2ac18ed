"""mtpp.report.readme: README result blocks are rebuilt from run outputs, with commands and commit, never typed."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from mtpp.crossval import GROUPS
from mtpp.report import readme
from mtpp.report.text import summary_table


def _metrics(scale: float) -> dict:
    m = {f"test/{k}_{t}s": scale * t for k in ("ADE", "FDE") for t in range(1, 7)}
    m |= {f"baseline/cv/test/{k}_{t}s": 2 * scale * t for k in ("ADE", "FDE") for t in range(1, 7)}
    return m


def test_blocks_and_fill(tmp_path: Path, monkeypatch):
    monkeypatch.setattr(readme, "ROOT", tmp_path)
    main = {
        **_metrics(0.123),
        "code/commit": "abc123",
        "code/dirty": False,
        "choice/smoothing": "filter",
        "choice/target": "raw",
        "choice/leaks_future": False,
        "run/baseline_rows": ["cv"],
    }
    (tmp_path / "main").mkdir()
    (tmp_path / "main" / "metrics.json").write_text(json.dumps(main))
    for kind in ("synthetic", "real"):
        d = tmp_path / f"compare-{kind}"
        d.mkdir()
        d.joinpath("compare.json").write_text(
            json.dumps(
                {
                    "split": "test",
                    "methods": {"CV": {"test/samples": 42.0}},
                    "table": f"| {kind} table |",
                    "code/commit": "abc123",
                    "choice/smoothing": "track",
                    "choice/target": "raw",
                    "choice/leaks_future": True,
                }
            )
        )
    (tmp_path / "eval-real").mkdir()
    (tmp_path / "eval-real" / "metrics.json").write_text(json.dumps({"data/kept": 698, "data/dropped_off_lane": 822}))
    main |= {"data/kept": 27040, "data/candidates": 33976}
    (tmp_path / "main" / "metrics.json").write_text(json.dumps(main))
    stats = {k: 1.0 for k in readme.realism_table.__globals__["STATS"]}
    (tmp_path / "realism").mkdir()
    (tmp_path / "realism" / "realism.json").write_text(
        json.dumps(
            {
                "sources": {"default": stats, "real": {**stats, "moving_share": 0.5}},
                "reference": "real",
                "code/commit": "abc123",
            }
        )
    )
    (tmp_path / "crossval").mkdir()
    (tmp_path / "crossval" / "crossval.json").write_text(
        json.dumps(
            {
                "folds": {"recipe": ["scene-1", "scene-2"]},
                "scenes_without_samples": ["scene-3"],
                "table": "| cv table |",
                "seconds": {"recipe": {"scene-1": 600.0, "scene-2": 60.0}},
                "pretrain_seconds": 540.0,
                "code/commit": "abc123",
                "choice/smoothing": "filter",
                "choice/target": "raw",
                "choice/leaks_future": False,
            }
        )
    )
    out = readme.blocks()
    assert set(out) == {
        "main",
        "realism",
        "compare-synthetic",
        "compare-real",
        "processing",
        "crossval",
        "crossval-ablations",
    }
    assert (
        out["crossval-ablations"].startswith("Not run at this commit")
        and "--methods no-bands no-shrink" in out["crossval-ablations"]
    )
    # with the seed replicates: their table, one row per seed and the mean, and CV
    keys = [f"{k}_{t}s" for k in ("ADE", "FDE") for t in range(1, 7)]
    base = json.loads((tmp_path / "crossval" / "crossval.json").read_text())
    for seed, v in ((0, 1.0), (1, 2.0), (2, 4.5), (3, 1.0), (4, 4.0)):
        folder = tmp_path / ("crossval" if seed == 0 else f"crossval-seed{seed}")
        folder.mkdir(exist_ok=True)
        mtpp = dict.fromkeys(keys, v) | {"lane_labels": [1.0, 8.0, 1.0], "lane_recall_side": float("nan")}
        methods = {m: {"MTPP": mtpp, "CV": dict.fromkeys(keys, 9.0)} for m in GROUPS["seeds"]}
        (folder / "crossval.json").write_text(json.dumps({**base, "methods": methods, "code/commit": f"c{seed}"}))
        if seed == 2:  # seeds 1 and 2 only: their rows, and the seeds not run named with their commands
            part = readme.blocks()["crossval-seeds"]
            assert "mean of 3" in part and "--extra seed=3`" in part and "Not run at this commit: seed 3" in part
    seeded = readme.blocks()["crossval-seeds"]
    assert "Not run" not in seeded
    assert "| MTPP (experiment=real) | 1 | 2.00 | 2.00 |" in seeded and "| 2 | 4.50 |" in seeded
    assert "| MTPP (experiment=real) | mean of 5 | 2.50 |" in seeded and "| CV | – | 9.00 |" in seeded
    assert "`c0, c1, c2, c3, c4`" in seeded and "--extra seed=4" in seeded and "--extra seed=0" in seeded
    assert set(readme.crossval_blocks()) == {"crossval", "crossval-ablations", "crossval-seeds"}  # --only's, alone
    (tmp_path / "crossval-ablations").mkdir()  # some ablations run: their table, and the others named
    (tmp_path / "crossval-ablations" / "crossval.json").write_text(
        json.dumps({**base, "methods": {m: {} for m in GROUPS["ablations"][1:]}, "table": "| ablations |"})
    )
    ablations = readme.crossval_blocks()["crossval-ablations"]
    assert "| ablations |" in ablations and ablations.endswith("Not run at this commit: no-bands.")
    assert readme.realism_block()["realism"] == out["realism"]
    page = tmp_path / "README.md"  # --only rewrites the named block and leaves the others as they are
    page.write_text(
        "<!-- results:realism -->\nold\n<!-- /results:realism -->\n"
        "<!-- results:main -->\nkept\n<!-- /results:main -->\n"
    )
    readme.main(["--only", "realism", "--readme", str(page)])
    assert out["realism"] in page.read_text() and "kept" in page.read_text() and "old" not in page.read_text()
    (tmp_path / "crossval" / "crossval.json").write_text(json.dumps(base))
    assert "| moving share (> 3 m in 6 s) | 100.0% | 50.0% | 2.00 ✗ | 0.7-1.4x |" in out["realism"]
    assert "scene-1, scene-2; no samples, so no fold: scene-3" in out["crossval"] and "| cv table |" in out["crossval"]
    assert "recipe 11 min" in out["crossval"] and "pre-training 9 min" in out["crossval"]
    # no tables runs: no tables block
    assert "| kept | 27,040 | 698 |" in out["processing"] and "| dropped_off_lane | – | 822 |" in out["processing"]
    assert summary_table(main, ["cv"]) in out["main"] and "| CV | 0.25 |" in out["main"]
    assert "`abc123`" in out["main"] and "python train.py experiment=quick" in out["main"]
    assert "LEAKS THE FUTURE" in out["compare-real"] and "42 samples" in out["compare-real"]
    text = "a\n<!-- results:main -->\nold 9.99\n<!-- /results:main -->\nb\n"
    new = readme.fill(text, {"main": out["main"]})
    assert (
        "old 9.99" not in new
        and new.startswith("a\n<!-- results:main -->\n")
        and new.endswith("<!-- /results:main -->\nb\n")
    )
    assert readme.fill(new, {"main": out["main"]}) == new  # idempotent
    with pytest.raises(SystemExit, match="no block"):
        readme.fill("nothing here", {"main": "x"})


def test_readme_has_every_block():
    text = (Path(__file__).parents[2] / "README.md").read_text()
    for name in (
        "main",
        "realism",
        "compare-synthetic",
        "compare-real",
        "processing",
        "tables",
        "crossval",
        "crossval-seeds",
        "crossval-ablations",
        "crossval-speed",
    ):
        assert f"<!-- results:{name} -->" in text and f"<!-- /results:{name} -->" in text


def test_only_blocks_have_their_steps():
    from mtpp.report import pipeline

    assert list(readme.ONLY) == list(pipeline.BLOCK_STEPS)
    names = {st.name for st in pipeline.STEPS}
    assert all(set(steps) <= names for steps in pipeline.BLOCK_STEPS.values())
