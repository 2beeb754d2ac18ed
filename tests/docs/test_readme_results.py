"""mtpp.report.readme: README result blocks are rebuilt from run outputs, with commands and commit, never typed."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from mtpp.crossval import GROUPS
from mtpp.report import pipeline, readme
from mtpp.report.text import summary_table


def _metrics(scale: float) -> dict:
    m = {f"test/{k}_{t}s": scale * t for k in ("ADE", "FDE") for t in range(1, 7)}
    m |= {f"baseline/cv/test/{k}_{t}s": 2 * scale * t for k in ("ADE", "FDE") for t in range(1, 7)}
    return m


def test_blocks_and_fill(tmp_path: Path, monkeypatch):
    monkeypatch.setattr(readme, "ROOT", tmp_path)
    monkeypatch.setattr(pipeline, "ROOT", tmp_path)  # the step records the stamps read: none here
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
        and "--methods ridge world-round2 no-bands no-shrink" in out["crossval-ablations"]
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
    assert readme.main_blocks() == {k: out[k] for k in ("main", "processing")}  # --only main, alone
    (tmp_path / "crossval-ablations").mkdir()  # some ablations run: their table, and the others named
    (tmp_path / "crossval-ablations" / "crossval.json").write_text(
        json.dumps({**base, "methods": {m: {} for m in GROUPS["ablations"][1:]}, "table": "| ablations |"})
    )
    ablations = readme.crossval_blocks()["crossval-ablations"]
    assert "| ablations |" in ablations and ablations.endswith("Not run at this commit: ridge.")
    assert readme.realism_block()["realism"] == out["realism"]
    site = _copy_pages(tmp_path / "site")  # --only rewrites the named block in its page, the others stay as they are
    before = {p: (site / p).read_text() for p in set(readme.PAGES.values())}
    readme.main(["--only", "realism", "--root", str(site)])
    data = (site / readme.PAGES["realism"]).read_text()
    assert out["realism"] in data and readme.headline.block_body(data, "processing") in before["docs/data.md"]
    for page in set(readme.PAGES.values()) - {"docs/data.md"}:  # the headline re-rendered from the same rows
        assert (site / page).read_text() == before[page], page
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
    with pytest.raises(SystemExit, match="^mtpp: error: docs/x.md has no block <!-- results:main -->"):
        readme.fill("nothing here", {"main": "x"}, "docs/x.md")


ROOT = Path(__file__).parents[2]


def _copy_pages(site: Path) -> Path:
    """The checkout's README.md and docs/*.md under `site`."""
    for page in ["README.md", *(str(p.relative_to(ROOT)) for p in (ROOT / "docs").glob("*.md"))]:
        (site / page).parent.mkdir(parents=True, exist_ok=True)
        (site / page).write_text((ROOT / page).read_text())
    return site


def test_every_block_is_in_its_page():
    """Each block of PAGES is once in its page and in no other; no page holds a block PAGES does not know."""
    pages = ["README.md", *(str(p.relative_to(ROOT)) for p in sorted((ROOT / "docs").glob("*.md")))]
    found = {}
    for page in pages:
        for name in re.findall(r"^<!-- results:([\w-]+) -->$", (ROOT / page).read_text(), re.M):
            found.setdefault(name, []).append(page)
    assert found == {name: [page] for name, page in readme.PAGES.items()}
    for name, page in readme.PAGES.items():
        assert (ROOT / page).read_text().count(f"<!-- /results:{name} -->") == 1, (name, page)
    assert set(readme.PAGES) >= {"headline", *readme.ONLY}


def test_write_pages_checks_every_page_before_writing_any(tmp_path: Path):
    (tmp_path / "docs").mkdir()
    (tmp_path / "docs" / "results.md").write_text("<!-- results:main -->\nold\n<!-- /results:main -->\n")
    (tmp_path / "docs" / "data.md").write_text("no blocks here\n")
    with pytest.raises(SystemExit, match="^mtpp: error: docs/data.md has no block <!-- results:realism -->"):
        readme.write_pages(tmp_path, {"main": "new", "realism": "x"})
    assert "old" in (tmp_path / "docs" / "results.md").read_text()  # nothing written
    texts = readme.write_pages(tmp_path, {"main": "new"})
    assert (tmp_path / "docs" / "results.md").read_text() == texts["docs/results.md"]
    assert "new\n<!-- /results:main -->" in texts["docs/results.md"] and not list(tmp_path.rglob("*.tmp"))
    with pytest.raises(SystemExit, match="no page for the blocks nope"):
        readme.write_pages(tmp_path, {"nope": "x"})


def test_the_readme_headline_is_its_blocks_rows():
    """The README's headline is what headline.py renders from the blocks the docs hold now: never typed."""
    body = readme.headline.block_body((ROOT / "README.md").read_text(), "headline")
    assert body is not None and body.rstrip() == readme.headline_block(ROOT)["headline"].rstrip()


def test_only_blocks_have_their_steps():
    from mtpp.report import results

    assert list(readme.ONLY) == list(results.BLOCK_STEPS)
    names = {st.name for st in results.STEPS}
    assert all(set(steps) <= names for steps in results.BLOCK_STEPS.values())
