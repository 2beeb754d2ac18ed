"""Physics baselines are exact on the motions they model."""

from __future__ import annotations

import numpy as np
import pytest

from mtpp.baselines.physics import constant_acceleration, constant_velocity, ctrv, kalman_prediction
from mtpp.data.smoothing import make_cv_kalman_filter

DT = 0.5
H, F = 5, 12


def _times(a: int, b: int) -> np.ndarray:
    return np.arange(a, b) * DT  # s


def _line(v, t):  # (len(t), 2)
    return np.asarray(v)[None] * t[:, None]


def test_constant_velocity_exact_on_line():
    t_h, t_f = _times(-H + 1, 1), _times(1, F + 1)
    vs = [(3.0, 1.0), (-2.0, 0.5), (0.0, 0.0)]
    hist = np.stack([_line(v, t_h) for v in vs])  # (3, H, 2)
    fut = np.stack([_line(v, t_f) for v in vs])
    pred = constant_velocity(hist, F, DT)
    assert pred.shape == (3, F, 2)
    np.testing.assert_allclose(pred, fut, atol=1e-9)


def test_constant_acceleration_exact_on_quadratic():
    a, v0, p0 = np.array([1.2, -0.4]), np.array([5.0, 2.0]), np.array([10.0, -3.0])

    def p(t):
        return p0 + v0 * t[:, None] + 0.5 * a * t[:, None] ** 2

    pred = constant_acceleration(p(_times(-H + 1, 1))[None], F, DT)
    np.testing.assert_allclose(pred[0], p(_times(1, F + 1)), atol=1e-9)


@pytest.mark.parametrize("omega", [0.3, -0.5, 1e-9])
def test_ctrv_exact_on_circle(omega):
    speed = 8.0  # m/s
    th0 = 0.7

    def p(t):
        if abs(omega) < 1e-6:
            return np.stack([np.cos(th0), np.sin(th0)]) * speed * t[:, None]
        r = speed / omega
        x = r * (np.sin(th0 + omega * t) - np.sin(th0))
        y = -r * (np.cos(th0 + omega * t) - np.cos(th0))
        return np.stack([x, y], axis=-1)

    pred = ctrv(p(_times(-H + 1, 1))[None], F, DT)
    assert np.abs(pred[0] - p(_times(1, F + 1))).max() < 1e-6


def test_ctrv_slow_agent_goes_straight():
    hist = np.array([[[0.0, 0.0], [0.01, 0.0], [0.01, 0.01]]])  # jitter, no real turn
    pred = ctrv(hist, 4, DT)
    np.testing.assert_allclose(pred[0], hist[0, -1] + np.outer(np.arange(1, 5), [0.0, 0.01]), atol=1e-12)


def test_kalman_close_to_exact_on_line():
    v = np.array([4.0, -1.0])
    hist = _line(v, _times(-H + 1, 1))[None]
    pred = kalman_prediction(hist, F, DT)
    np.testing.assert_allclose(pred[0], _line(v, _times(1, F + 1)), atol=1e-6)


def test_kalman_matches_filterpy():
    rng = np.random.default_rng(0)
    hist = rng.normal(size=(3, H, 2)).cumsum(axis=1)
    pred = kalman_prediction(hist, F, DT, process_noise=1.0, measurement_noise=0.3)
    for b in range(3):
        kf = make_cv_kalman_filter(hist[b, 0], hist[b, 1], DT, 1.0, 0.3)
        for z in hist[b, 1:]:
            kf.predict()
            kf.update(z)
        ref = []
        for _ in range(F):
            kf.predict()
            ref.append(kf.x[:2, 0].copy())
        np.testing.assert_allclose(pred[b], np.array(ref), atol=1e-9)


def test_short_histories_fall_back():
    one = np.array([[[1.0, 2.0]]])
    for fn in (constant_velocity, constant_acceleration, ctrv, kalman_prediction):
        np.testing.assert_array_equal(fn(one, 3, DT)[0], np.tile([1.0, 2.0], (3, 1)))
    two = np.array([[[0.0, 0.0], [1.0, 0.0]]])
    for fn in (constant_acceleration, ctrv, kalman_prediction):
        np.testing.assert_allclose(fn(two, 3, DT)[0], [[2, 0], [3, 0], [4, 0]], atol=1e-9)
    with pytest.raises(ValueError):
        constant_velocity(np.zeros((2, 3)))
