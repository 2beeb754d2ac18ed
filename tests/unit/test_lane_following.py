"""LANE_CV (mtpp.baselines.lane_following) on hand-built lanes: it drives along the middle lane at the last step's
speed, blended from the CV path (w = t / horizon), and falls back to CV without a middle lane or below min_speed."""

from __future__ import annotations

import numpy as np
import pytest

from mtpp.baselines.lane_following import lane_following, lane_path
from mtpp.baselines.physics import constant_velocity

T = 12
W = (np.arange(1, T + 1) / T)[:, None]  # (T, 1) the blend weight of the lane


def history(step: tuple[float, float], start=(0.0, 0.0), n: int = 5) -> np.ndarray:
    """(1, n, 2): a straight history ending at `start`, `step` m per keyframe."""
    k = np.arange(-(n - 1), 1)[:, None]
    return (np.asarray(start) + k * np.asarray(step))[None]


def three(middle: np.ndarray, points: int = 18) -> tuple[np.ndarray, np.ndarray]:
    """(1, 3, P, 2) lanes with `middle` zero-padded to P points, and the mask (middle only)."""
    lanes = np.zeros((1, 3, points, 2))
    lanes[0, 1, : len(middle)] = middle
    return lanes, np.array([[False, True, False]])


def test_straight_lane_beside_the_car_pulls_the_path_onto_it():
    lane = np.stack([np.arange(18) * 5.0, np.zeros(18)], 1)  # along +x, y = 0
    hist = history((5.0, 0.0), start=(0.0, 1.0))  # 10 m/s along +x, 1 m left of the lane
    lanes, mask = three(lane)
    out = lane_following(hist, lanes, mask)[0]
    t = np.arange(1, T + 1)
    np.testing.assert_allclose(out[:, 0], 5.0 * t, atol=1e-9)  # the same speed along the lane as CV
    np.testing.assert_allclose(out[:, 1], 1.0 * (1 - W[:, 0]), atol=1e-9)  # CV's offset, blended away by 6 s


def test_a_bend_is_followed_at_constant_speed():
    r = 40.0  # a quarter circle of radius 40 m, left turn, from (0, 0) heading +x
    a = np.linspace(0, np.pi / 2, 200)
    arc = np.stack([r * np.sin(a), r - r * np.cos(a)], 1)
    tail = arc[-1] + np.stack([np.zeros(20), np.arange(1, 21) * 5.0], 1)  # then straight along +y
    lane = np.concatenate([arc, tail])
    lanes = np.zeros((1, 3, len(lane), 2))
    lanes[0, 1] = lane
    hist = history((2.5, 0.0))  # 5 m/s along +x at the arc's start
    path, has = lane_path(lanes[:, 1], hist[:, -1], 2.5 * np.arange(1, T + 1)[None])
    s = 2.5 * np.arange(1, T + 1)  # 30 m in 6 s: still on the arc (quarter length 62.8 m)
    expected = np.stack([r * np.sin(s / r), r - r * np.cos(s / r)], 1)
    assert has[0] and np.abs(path[0] - expected).max() < 0.01  # the chords of 200 points
    out = lane_following(hist, lanes, np.array([[False, True, False]]))[0]
    cv = constant_velocity(hist)[0]
    np.testing.assert_allclose(out, (1 - W) * cv + W * path[0], atol=1e-9)
    np.testing.assert_allclose(out[-1], expected[-1], atol=0.01)  # at the horizon: on the lane


def test_past_the_lane_end_it_goes_on_along_the_last_segment():
    lane = np.stack([np.arange(4) * 5.0, np.zeros(4)], 1)  # 15 m of lane, then padding
    lanes, _ = three(lane)
    path, _ = lane_path(lanes[:, 1], np.zeros((1, 2)), np.array([[10.0, 15.0, 40.0]]))
    np.testing.assert_allclose(path[0], [[10, 0], [15, 0], [40, 0]], atol=1e-9)


def test_projection_starts_where_the_car_is_along_the_lane():
    lane = np.stack([np.arange(-2, 16) * 5.0, np.full(18, -2.0)], 1)  # starts 10 m behind the car, 2 m to its right
    lanes, _ = three(lane)
    path, _ = lane_path(lanes[:, 1], np.zeros((1, 2)), np.array([[0.0, 7.0]]))
    np.testing.assert_allclose(path[0], [[0, -2], [7, -2]], atol=1e-9)


@pytest.mark.parametrize("case", ["no middle lane", "slow", "one point"])
def test_falls_back_to_cv(case):
    lane = np.stack([np.arange(18) * 5.0, np.full(18, 3.0)], 1)
    lanes, mask = three(lane)
    hist = history((5.0, 0.5))
    if case == "no middle lane":
        mask = np.array([[True, False, True]])
        lanes[0, 0], lanes[0, 2] = lane, lane
    elif case == "slow":
        hist = history((0.2, 0.0))  # 0.4 m/s < min_speed 0.5
    else:
        lanes, mask = three(lane[:1])
    np.testing.assert_allclose(lane_following(hist, lanes, mask), constant_velocity(hist), atol=1e-12)


def test_batched_rows_are_independent():
    straight = np.stack([np.arange(18) * 5.0, np.zeros(18)], 1)
    a_l, a_m = three(straight)
    b_l, b_m = three(straight[:1])  # falls back to CV
    hist = np.concatenate([history((5.0, 0.0), start=(0.0, 1.0)), history((3.0, 1.0))])
    both = lane_following(hist, np.concatenate([a_l, b_l]), np.concatenate([a_m, b_m]))
    np.testing.assert_allclose(both[0], lane_following(hist[:1], a_l, a_m)[0])
    np.testing.assert_allclose(both[1], constant_velocity(hist[1:])[0])
