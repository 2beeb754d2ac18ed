"""mtpp.report.headline: the README's first-screen table is copied, cell by cell, from the other blocks' tables."""

from __future__ import annotations

import pytest

from mtpp.report import headline

STAMP = "Made by `make results` at commit `{}`; inputs `smoothing=filter`, targets `raw`.\n\n"
COMPARE = "| method | ADE 6s | FDE 1s | FDE 3s | FDE 6s | samples |\n|---|---:|---:|---:|---:|---:|\n"
CROSSVAL = "| method | ADE@6s | FDE@1s | FDE@3s | FDE@6s | samples |\n|---|---:|---:|---:|---:|---:|\n"


def _bodies() -> dict[str, str]:
    recipe = headline.RECIPE
    return {
        "compare-synthetic": STAMP.format("aaa")
        + COMPARE
        + "| CV | 3.50 | 0.40 | 2.60 | 8.60 | 99 |\n| MTPP | 2.50 | 0.50 | 1.80 | **6.00** | 99 |\n"
        + "| Trajectron++ | 2.10 | 0.20 | 1.40 | 5.50 | 99 |\n| LANE_CV | 3.30 | 0.40 | 2.40 | 8.10 | 99 |\n"
        + "| MTPP paper-sized | 2.30 | 0.70 | 1.70 | 5.40 | 99 |\n| MTPP CPU-sized | 2.40 | 0.50 | 1.80 | 5.45 | 99 |\n"
        + "| Trajectron++ with a map | 2.60 | 0.30 | 1.80 | 6.60 | 99 |\n"
        + "\n| method | predictions |\n|---|---:|\n| CV | 7 |\n",
        "crossval": STAMP.format("bbb")
        + "Folds (test scene each): scene-1, scene-2, scene-3. Metres.\n\n"
        + CROSSVAL
        + f"| {recipe} | 1.90 | 0.30 | 1.50 | 4.40 | 77 |\n| CV | 2.10 | 0.30 | 1.60 | 4.90 | 77 |\n",
        "crossval-seeds": STAMP.format("bbb, ccc")
        + "| method | seed | FDE@1s | FDE@3s | FDE@6s |\n|---|---:|---:|---:|---:|\n"
        + f"| {recipe} | 0 | 0.30 | 1.50 | 4.40 |\n| {recipe} | 1 | 0.30 | 1.50 | 4.70 |\n"
        + f"| {recipe} | mean of 2 | 0.30 | 1.50 | 4.55 |\n| CV | – | 0.30 | 1.60 | 4.90 |\n",
        "compare-real": STAMP.format("ddd")
        + COMPARE
        + "| CV | 2.20 | 0.30 | 1.60 | 5.00 | 88 |\n| Trajectron++-real-LOSO | 3.20 | 0.40 | 2.40 | 7.70 | 88 |\n"
        + "| LANE_CV | 2.00 | 0.35 | 1.55 | 4.30 | 88 |\n| MTPP-recipe-LOSO | 1.95 | 0.31 | 1.52 | 4.35 | 88 |\n"
        + "| Trajectron++-synthetic-then-real-LOSO | 2.70 | 0.42 | 2.10 | 6.40 | 88 |\n",
        "main": STAMP.format("aaa") + "It took 12.5 min on the machine that made it (data processing included).\n",
    }


LINKS = dict.fromkeys(["compare-synthetic", "crossval", "crossval-seeds", "compare-real"], "docs/results.md")


def test_render_copies_each_cell_from_its_block():
    text = headline.render(_bodies(), LINKS)
    rows = {line.split(" | ")[1]: line for line in text.splitlines() if line.startswith("| ") and " | " in line}
    assert (
        "| 2.50 | 0.50 | 1.80 | 6.00 | 99 | [`compare-synthetic`](docs/results.md) (`aaa`) |"
        in rows["MTPP, main job (`make run`, 12 epochs)"]
    )
    assert "| 2.10 | 0.20 | 1.40 | 5.50 | 99 |" in rows["Trajectron++, equal budget"]
    assert "| 2.30 | 0.70 | 1.70 | 5.40 | 99 |" in rows["MTPP paper-sized, equal budget"]
    assert "| 2.60 | 0.30 | 1.80 | 6.60 | 99 |" in rows["Trajectron++ with a map, equal budget"]
    assert (
        "| 1.95 | 0.31 | 1.52 | 4.35 | 88 | [`compare-real`](docs/results.md) (`ddd`) |"
        in rows["MTPP, `experiment=real` (seed 0)"]
    )
    assert (
        "| 2.70 | 0.42 | 2.10 | 6.40 | 88 |"
        in rows["Trajectron++, pre-trained on the world, fine-tuned on the real scenes"]
    )
    seeds = rows["MTPP, `experiment=real`, mean of 2 seeds"]
    assert "| – | 0.30 | 1.50 | 4.55 | – | [`crossval-seeds`](docs/results.md) (`bbb, ccc`) |" in seeds
    assert "| 3.20 | 0.40 | 2.40 | 7.70 | 88 |" in rows["Trajectron++, trained on the real scenes"]
    cv = [line for line in text.splitlines() if line.startswith("| ") and line.split(" | ")[1] == "CV"]
    assert [c.split(" | ")[5] for c in cv] == ["8.60", "5.00"]  # each block's own CV, not another's
    lane = [line for line in text.splitlines() if line.startswith("| ") and line.split(" | ")[1] == "LANE_CV"]
    assert [c.split(" | ")[5] for c in lane] == ["8.10", "4.30"]
    assert "3 nuScenes-mini scenes (scene-1, scene-2, scene-3)" in text and "chosen on these" in text
    assert "(train on 2) the recipe's FDE@6s runs from 4.40 to 4.70" in text and "took 12.5 min" in text
    assert "`compare-real` scores 88 samples at `ddd`, `crossval` 77 at `bbb`" in text


def test_render_refuses_a_missing_block_or_row():
    bodies = _bodies()
    with pytest.raises(SystemExit, match="needs the results blocks crossval-seeds"):
        headline.render({k: v for k, v in bodies.items() if k != "crossval-seeds"}, LINKS)
    bodies["compare-real"] = bodies["compare-real"].replace("MTPP-recipe-LOSO", "another method")
    with pytest.raises(SystemExit, match="block compare-real has no row 'MTPP-recipe-LOSO'"):
        headline.render(bodies, LINKS)


def test_first_table_reads_the_method_table_only():
    body = "text\n\n| a | b |\n|---|---|\n| 1 | 2 |\n\n| method | FDE_6s |\n|---|---:|\n| X | **1.00** |\n"
    assert headline.first_table(body) == [{"method": "X", "FDE@6s": "1.00"}]
    assert headline.block_body("<!-- results:x -->\nhi\n<!-- /results:x -->", "x") == "hi\n"
    assert headline.commit_of("no stamp") == "unknown"
