"""mtpp.report.braking: the braking factor on CV, fitted leave-one-scene-out by the recipe's least squares. Known
answers: scenes whose cars all end at 0.8x their CV path give f = 0.2 and predict a held-out scene exactly; cars
driving CV give f = 0, i.e. CV; the report's CV column is CV's error."""

from __future__ import annotations

import numpy as np
import torch

from mtpp.report.braking import braking_paths, report

T = 12


def samples(scale_per_scene: list[float], per_scene: int = 4, speed: float = 10.0) -> dict[str, np.ndarray]:
    """Cars along +x at `speed` (m/s) + a little per sample, each scene's future `scale` times its CV path."""
    n = len(scale_per_scene) * per_scene
    feats = np.zeros((n, 5, 6), np.float32)
    future = np.zeros((n, T, 2), np.float32)
    scene = np.repeat(np.arange(len(scale_per_scene)), per_scene)
    for i in range(n):
        step = (speed + 0.5 * (i % per_scene)) * 0.5  # m per 0.5 s
        feats[i, :, 0] = np.arange(-4, 1) * step
        future[i, :, 0] = scale_per_scene[scene[i]] * step * np.arange(1, T + 1)
    return {
        "features": feats,
        "future": future,
        "lanes": np.zeros((n, 3, 18, 2), np.float32),
        "lane_mask": np.zeros((n, 3), bool),
        "scene": scene,
        "names": np.array([f"scene-{k}" for k in range(len(scale_per_scene))]),
    }


def _paths(s: dict, shrink: bool):
    feats = torch.as_tensor(s["features"], dtype=torch.float64)
    cv = (feats[:, -1, :2] - feats[:, -2, :2])[:, None] * torch.arange(1, T + 1, dtype=torch.float64)[None, :, None]
    band = torch.zeros(len(cv), dtype=torch.long)
    future = torch.as_tensor(s["future"], dtype=torch.float64)
    return braking_paths(cv, future, band, 1, torch.as_tensor(s["scene"]), shrink), future, cv


def test_uniform_braking_is_learnt_and_predicts_held_out_scenes_exactly():
    for shrink in (False, True):
        (paths, factors), future, _cv = _paths(samples([0.8, 0.8, 0.8]), shrink)
        assert set(factors) == {0, 1, 2}
        for f in factors.values():
            assert torch.allclose(f, torch.full((1, T), 0.2, dtype=torch.float64), atol=1e-9)
        assert torch.allclose(paths, future, atol=1e-5)


def test_cars_driving_cv_keep_cv():
    (paths, factors), _future, cv = _paths(samples([1.0, 1.0, 1.0]), shrink=True)
    assert all(float(f.abs().max()) < 1e-9 for f in factors.values())
    assert torch.allclose(paths, cv)


def test_scene_specific_braking_is_shrunk_by_the_nested_choice():
    """Two scenes brake hard, one drives CV: as fitted, the held-out CV scene is slowed; the nested
    leave-one-training-scene-out (fitted on one braking scene, scored on the other) keeps the braking, while for a
    held-out braking scene the training pair disagrees, so its multiplier is below 1."""
    (fitted, f_fit), future, cv = _paths(samples([0.5, 0.5, 1.0]), shrink=False)
    (shrunk, f_shr), _, _ = _paths(samples([0.5, 0.5, 1.0]), shrink=True)
    assert torch.allclose(f_fit[2], torch.full((1, T), 0.5, dtype=torch.float64), atol=1e-9)  # both trainers brake
    assert torch.allclose(f_shr[2], f_fit[2], atol=1e-9)  # and agree with each other
    assert float(f_shr[0][0, -1]) < float(f_fit[0][0, -1])  # trainers 0.5 and 1.0 disagree: shrunk


def test_report_prints_cv_error_and_folds():
    s = samples([0.8, 0.9, 1.0])
    text = report(s)
    step = s["features"][:, -1, 0] - s["features"][:, -2, 0]  # m per 0.5 s along +x
    cv_fde = float(np.mean(np.abs(s["future"][:, -1, 0] - step * T)))
    row = next(line for line in text.splitlines() if line.startswith("| >= 8 |"))
    assert f"| {cv_fde:.2f} |" in row and "| 12 | 3 |" in row
    assert all(f"scene-{k}" in text for k in range(3))
