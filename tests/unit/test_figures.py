"""The figure functions write commit-sized PNGs on a tiny synthetic world."""

from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np
import pytest
from matplotlib.colors import to_rgb

from mtpp.report import figures as F

WORLD = [
    "+world.scenes=3",
    "+world.seed=1",
    "+world.grid=[4,3]",
    "+world.missing_connectors=0.1",
]  # = conftest.TINY_WORLD


@pytest.fixture(scope="module")
def cache(tiny_world, tmp_path_factory):
    data = tmp_path_factory.mktemp("fig-data")
    return F.open_cache(
        overrides=[f"paths.data_dir={data}", f"data.dataroot={tiny_world.parent}", "data.process_workers=1", *WORLD]
    )


def test_lane_processing_figure(cache, tmp_path):
    row = F.pick_samples(cache, 1)[0]
    scene = F.load_scene(cache, cache.sample_id(row)[0])
    steps = F.lane_steps(scene, cache, row)
    # the recomputed selection is the cached one (frame -> world)
    a = cache.arrays
    cached = F.frame_to_world(a["lanes"][row], np.asarray(a["origin"][row]), float(a["rotation"][row]))
    mask = steps.selection.mask
    assert np.array_equal(mask, a["lane_mask"][row])
    assert np.allclose(cached[mask], steps.selection.points[mask], atol=1e-3)
    assert steps.kept and set(steps.kept).isdisjoint(steps.removed)
    png = F.plot_lane_processing(steps, tmp_path / "lanes.png", F.sample_title(cache, row))
    assert png.read_bytes()[:4] == b"\x89PNG" and png.stat().st_size < 150_000


def test_stopped_agent_takes_its_heading(cache, tmp_path):
    """A (nearly) stopped agent's direction X_t is its annotated heading, as in training (agent_direction):
    the figure's recomputed selection is the cached one for it too."""
    p = F.ProcessConfig(**cache.meta["process"])
    hist = np.asarray(cache.arrays["history"])  # (N, H+1, 2) frame
    step = np.linalg.norm(hist[:, -1] - hist[:, -2], axis=1)  # (N,) m in the last 0.5 s
    stopped = np.flatnonzero(step < p.min_direction_speed * 0.5)
    assert len(stopped), "the tiny world has no stopped vehicle (traffic lights)"
    row = int(stopped[0])
    scene_name, inst, t = cache.sample_id(row)
    scene = F.load_scene(cache, scene_name)
    steps = F.lane_steps(scene, cache, row)
    heading = scene.tracks[inst].heading[t]
    assert np.allclose(steps.direction, [np.cos(heading), np.sin(heading)])  # not the displacement
    assert np.array_equal(steps.selection.mask, cache.arrays["lane_mask"][row])
    a = cache.arrays
    cached = F.frame_to_world(a["lanes"][row], np.asarray(a["origin"][row]), float(a["rotation"][row]))
    assert np.allclose(cached[steps.selection.mask], steps.selection.points[steps.selection.mask], atol=1e-3)


def test_prediction_figure(cache, tmp_path):
    from mtpp.predictions import baseline_predictions, by_row

    rows = F.pick_samples(cache, 2)
    cv = by_row(baseline_predictions("cv", cache, rows), cache, rows)
    paths, _ = cv[rows[0]]
    fake = (np.repeat(paths, 3, axis=0) + np.arange(3)[:, None, None], np.array([0.2, 0.5, 0.3]))
    png = F.plot_predictions(cache, rows[0], {"three paths": fake, "CV": cv[rows[0]]}, tmp_path / "pred.png")
    assert png.read_bytes()[:4] == b"\x89PNG" and png.stat().st_size < 150_000
    image = plt.imread(png)  # (H, W, 4) two panels side by side, each with the three paths in their colours
    assert image.shape[1] > 1.8 * image.shape[0]
    colours = {tuple(np.round(np.array(to_rgb(c)) * 255).astype(int)) for c in F.PATH_COLOURS}
    pixels = {tuple(v) for v in np.round(image[..., :3] * 255).astype(int).reshape(-1, 3)}
    assert colours <= pixels, colours - pixels


def test_plot_cli(cache, tmp_path):
    F.main(["--cache", str(cache.folder), "--auto", "1", "--kind", "lanes", "predictions", "--out", str(tmp_path)])
    assert len(list(tmp_path.glob("lanes_*.png"))) == 1 and len(list(tmp_path.glob("predictions_*.png"))) == 1
    with pytest.raises(Exception, match="out of range"):
        F.resolve_sample(cache, 10**9)
    sid = cache.sample_id(3)
    assert F.resolve_sample(cache, f"{sid[0]}/{sid[1]}/{sid[2]}") == 3


SCENARIONET = __import__("pathlib").Path(__file__).parents[3] / "shared" / "data" / "nuscenes-mini-scenarionet"


@pytest.mark.skipif(not SCENARIONET.is_dir(), reason="shared ScenarioNet scenes not found")
def test_plot_cli_on_a_scenarionet_cache(tmp_path):
    """mtpp-plot works on any source, including one without a scene filter (ScenarioNet)."""
    cache = F.open_cache(
        overrides=[
            f"paths.data_dir={tmp_path / 'data'}",
            "data=scenarionet",
            f"data.dataroot={SCENARIONET}",
            "data.process_workers=1",
        ]
    )
    F.main(["--cache", str(cache.folder), "--auto", "1", "--kind", "lanes", "--out", str(tmp_path)])
    assert len(list(tmp_path.glob("lanes_*.png"))) == 1
