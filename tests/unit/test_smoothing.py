"""Kalman RTS smoothing: exact on CV lines, reduces noise, respects gaps, matches filterpy."""

from __future__ import annotations

import numpy as np
import pytest

from mtpp.data.smoothing import (
    cv_filter_batch,
    make_cv_kalman_filter,
    rts_smooth_filterpy,
    smooth_track,
    valid_segments,
)


def _line(T: int, v=(3.0, -1.5), p0=(100.0, 200.0), dt: float = 0.5) -> np.ndarray:
    return np.asarray(p0) + np.arange(T)[:, None] * dt * np.asarray(v)  # (T, 2) m


def test_constant_velocity_line_preserved():
    xy = _line(40)
    out = smooth_track(xy, np.ones(40, bool))
    assert np.abs(out - xy).max() < 1e-6


def test_noise_is_reduced():
    rng = np.random.default_rng(0)
    truth = _line(40)
    errs_raw, errs_s = [], []
    for _ in range(50):
        noisy = truth + rng.normal(scale=0.3, size=truth.shape)
        out = smooth_track(noisy, np.ones(40, bool), measurement_noise=0.3, process_noise=0.5)
        errs_raw.append(np.mean((noisy - truth) ** 2))
        errs_s.append(np.mean((out - truth) ** 2))
    rmse_raw, rmse_s = np.sqrt(np.mean(errs_raw)), np.sqrt(np.mean(errs_s))
    assert rmse_s < rmse_raw / 1.5, (rmse_raw, rmse_s)


def test_gaps_untouched_and_segments_independent():
    T = 30
    rng = np.random.default_rng(1)
    xy = _line(T) + rng.normal(scale=0.3, size=(T, 2))
    valid = np.ones(T, bool)
    valid[10:13] = False  # gap
    valid[20] = False
    valid[22] = False  # so step 21 is a length-1 segment
    xy[~valid] = np.nan
    out = smooth_track(xy, valid)
    assert np.isnan(out[~valid]).all()
    np.testing.assert_array_equal(out[21], xy[21])  # length-1 segment unchanged
    assert valid_segments(valid) == [(0, 10), (13, 20), (21, 22), (23, 30)]
    for a, b in valid_segments(valid):
        if b - a >= 2:
            np.testing.assert_allclose(out[a:b], smooth_track(xy[a:b], np.ones(b - a, bool)), atol=1e-12)
    # changing one segment does not move the others
    xy2 = xy.copy()
    xy2[:10] += 5.0
    out2 = smooth_track(xy2, valid)
    np.testing.assert_array_equal(out2[13:], out[13:])
    # values at invalid steps are kept as they were, even when finite
    xy3 = xy.copy()
    xy3[~valid] = 7.0
    np.testing.assert_array_equal(smooth_track(xy3, valid)[~valid], 7.0)


def test_disabled_returns_input_unchanged():
    xy = _line(10) + 0.1
    out = smooth_track(xy, np.ones(10, bool), enabled=False)
    np.testing.assert_array_equal(out, xy)


@pytest.mark.parametrize("T", [2, 3, 4, 7, 16, 41])
@pytest.mark.parametrize("noise", [(1.0, 0.3), (0.2, 0.5), (3.0, 0.1)])
def test_matches_filterpy_reference(T, noise):
    q, r = noise
    rng = np.random.default_rng(T)
    xy = rng.normal(size=(T, 2)).cumsum(axis=0) * 2.0 + 500.0
    ref = rts_smooth_filterpy(xy, 0.5, q, r)
    out = smooth_track(xy, np.ones(T, bool), 0.5, process_noise=q, measurement_noise=r)
    np.testing.assert_allclose(out, ref, atol=1e-8, rtol=0)


def test_forward_filter_matches_filterpy():
    rng = np.random.default_rng(3)
    z = rng.normal(size=(12, 2)).cumsum(axis=0)
    kf = make_cv_kalman_filter(z[0], z[1], 0.5, 1.0, 0.3)
    for zk in z[1:]:
        kf.predict()
        kf.update(zk)
    means, covs, _, _ = cv_filter_batch(z, 0.5, 1.0, 0.3)  # (T, 2, 2): state (pos, vel) x axis
    np.testing.assert_allclose(means[-1, 0], kf.x[:2, 0], atol=1e-10)
    np.testing.assert_allclose(means[-1, 1], kf.x[2:, 0], atol=1e-10)
    np.testing.assert_allclose(covs[-1], kf.P[::2, ::2], atol=1e-10)
