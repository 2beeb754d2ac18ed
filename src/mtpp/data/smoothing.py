"""Kalman filtering (causal, the default for inputs) and RTS smoothing of track positions, constant-velocity model.

Model, per axis (x and y are independent and identical): state (position m, velocity m/s),
white-acceleration process noise of std `process_noise` m/s² (Q from filterpy's
Q_discrete_white_noise), position measurements of std `measurement_noise` m. Initialisation is
two-point: position z0, velocity (z1 - z0) / dt with the covariance that those measurements imply,
so an exact constant-velocity line is reproduced exactly.

Because every covariance and gain depends only on the segment length (not the data), the filter and the
smoother are fixed linear maps z -> M_T z for each length T, built once per (T, dt, noise) with a batched
numpy pass and cached. The forward filter's map is lower triangular: the estimate at step k uses only
measurements 0..k, which is what makes `filter_track` safe for model inputs. `smooth_track` (RTS) uses
the whole segment, future included: only for targets, or the labelled paper-literal option.
`kf_filter_filterpy` / `rts_smooth_filterpy` are the filterpy references the tests compare against to 1e-8.
"""

from __future__ import annotations

from functools import lru_cache
from typing import Final

import numpy as np
from filterpy.common import Q_discrete_white_noise
from filterpy.kalman import KalmanFilter

# Chosen from physics and annotation statistics, not from any test metric: urban accelerations of 1-3 m/s²,
# and nuScenes box centres that are still to a few cm (stationary boxes: |2nd difference| p90 0.047 m).
DEFAULT_PROCESS_NOISE: Final[float] = 2.0  # m/s², std of the white acceleration
DEFAULT_MEASUREMENT_NOISE: Final[float] = 0.1  # m, std of a box-centre annotation


def cv_matrices(dt: float, process_noise: float) -> tuple[np.ndarray, np.ndarray]:
    """(F, Q) of the one-axis constant-velocity model, state (pos, vel)."""
    F = np.array([[1.0, dt], [0.0, 1.0]])
    Q = Q_discrete_white_noise(dim=2, dt=dt, var=process_noise**2)  # (2, 2)
    return F, Q


def initial_covariance(dt: float, measurement_noise: float) -> np.ndarray:
    """(2, 2) covariance of the two-point initialisation (z0, (z1 - z0) / dt), one axis."""
    r = measurement_noise**2
    return np.array([[r, -r / dt], [-r / dt, 2.0 * r / dt**2]])


def cv_filter_batch(
    z: np.ndarray,  # (T, B) positions of B one-axis series, m
    dt: float,
    process_noise: float,
    measurement_noise: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Forward KF over B series sharing covariances: (means (T,2,B), covs (T,2,2), means_p, covs_p).

    Step 0 is the two-point initialisation (needs T >= 2); steps k >= 1 predict and then update.
    """
    T, B = z.shape
    if T < 2:
        raise ValueError(f"the constant-velocity filter needs at least 2 steps, got {T}")
    F, Q = cv_matrices(dt, process_noise)
    r = measurement_noise**2
    means = np.empty((T, 2, B))
    means_p = np.empty((T, 2, B))
    covs = np.empty((T, 2, 2))
    covs_p = np.empty((T, 2, 2))
    means[0] = np.stack([z[0], (z[1] - z[0]) / dt])
    covs[0] = initial_covariance(dt, measurement_noise)
    means_p[0], covs_p[0] = means[0], covs[0]
    for k in range(1, T):
        xp = F @ means[k - 1]  # (2, B)
        Pp = F @ covs[k - 1] @ F.T + Q
        S = Pp[0, 0] + r
        K = Pp[:, 0] / S  # (2,)
        means[k] = xp + K[:, None] * (z[k] - xp[0])[None, :]
        IKH = np.eye(2) - np.outer(K, [1.0, 0.0])
        covs[k] = IKH @ Pp @ IKH.T + r * np.outer(K, K)  # Joseph form, as filterpy
        means_p[k], covs_p[k] = xp, Pp
    return means, covs, means_p, covs_p


def rts_smooth_batch(
    z: np.ndarray,  # (T, B) positions, m
    dt: float,
    process_noise: float,
    measurement_noise: float,
) -> np.ndarray:
    """Batched numpy RTS smoother for the one-axis CV model: smoothed states (T, 2, B)."""
    means, covs, _, _ = cv_filter_batch(z, dt, process_noise, measurement_noise)
    F, Q = cv_matrices(dt, process_noise)
    xs = means.copy()
    Ps = covs.copy()
    for k in range(len(z) - 2, -1, -1):
        Pp = F @ covs[k] @ F.T + Q
        C = covs[k] @ F.T @ np.linalg.inv(Pp)  # (2, 2) smoother gain
        xs[k] = means[k] + C @ (xs[k + 1] - F @ means[k])
        Ps[k] = covs[k] + C @ (Ps[k + 1] - Pp) @ C.T
    return xs


@lru_cache(maxsize=512)
def smoother_matrix(T: int, dt: float, process_noise: float, measurement_noise: float) -> np.ndarray:
    """(T, T) linear map from measured to smoothed positions of a length-T segment (one axis)."""
    S = rts_smooth_batch(np.eye(T), dt, process_noise, measurement_noise)[:, 0, :]  # (T, T)
    S.setflags(write=False)
    return S


@lru_cache(maxsize=512)
def filter_matrix(T: int, dt: float, process_noise: float, measurement_noise: float) -> np.ndarray:
    """(T, T) lower-triangular map from measured to forward-filtered positions of a length-T segment (one axis)."""
    if T == 1:
        M = np.ones((1, 1))
    else:
        M = cv_filter_batch(np.eye(T), dt, process_noise, measurement_noise)[0][:, 0, :]  # (T, T)
        M = np.tril(M)  # exact zeros above the diagonal (they are zero up to rounding already)
    M.setflags(write=False)
    return M


def make_cv_kalman_filter(
    z0: np.ndarray,  # (2,) first position, m
    z1: np.ndarray,  # (2,) second position, m
    dt: float,
    process_noise: float,
    measurement_noise: float,
) -> KalmanFilter:
    """filterpy KF, state (x, y, vx, vy), initialised from two positions (the state at z0's time)."""
    kf = KalmanFilter(dim_x=4, dim_z=2)
    kf.F = np.array([[1, 0, dt, 0], [0, 1, 0, dt], [0, 0, 1, 0], [0, 0, 0, 1]], dtype=float)
    kf.H = np.array([[1, 0, 0, 0], [0, 1, 0, 0]], dtype=float)
    kf.R = np.eye(2) * measurement_noise**2
    kf.Q = Q_discrete_white_noise(dim=2, dt=dt, var=process_noise**2, block_size=2, order_by_dim=False)
    z0, z1 = np.asarray(z0, dtype=float), np.asarray(z1, dtype=float)
    kf.x = np.concatenate([z0, (z1 - z0) / dt])[:, None]  # (4, 1)
    P1 = initial_covariance(dt, measurement_noise)
    kf.P = np.kron(P1, np.eye(2))  # (4, 4) in (x, y, vx, vy) order
    return kf


def _filterpy_forward(z: np.ndarray, dt: float, process_noise: float, measurement_noise: float):
    """filterpy forward pass over z (T, 2): (the filter, state means (T, 4, 1), covariances (T, 4, 4))."""
    kf = make_cv_kalman_filter(z[0], z[1], dt, process_noise, measurement_noise)
    means, covs = [kf.x.copy()], [kf.P.copy()]
    for zk in z[1:]:
        kf.predict()
        kf.update(zk)
        means.append(kf.x.copy())
        covs.append(kf.P.copy())
    return kf, np.array(means), np.array(covs)


def rts_smooth_filterpy(
    z: np.ndarray,  # (T, 2) positions, m, all valid, T >= 2
    dt: float = 0.5,
    process_noise: float = DEFAULT_PROCESS_NOISE,
    measurement_noise: float = DEFAULT_MEASUREMENT_NOISE,
) -> np.ndarray:
    """Reference: filterpy KalmanFilter forward pass + kf.rts_smoother; smoothed positions (T, 2)."""
    kf, means, covs = _filterpy_forward(z, dt, process_noise, measurement_noise)
    xs, _, _, _ = kf.rts_smoother(means, covs)
    return xs[:, :2, 0]


def kf_filter_filterpy(
    z: np.ndarray,  # (T, 2) positions, m, all valid, T >= 2
    dt: float = 0.5,
    process_noise: float = DEFAULT_PROCESS_NOISE,
    measurement_noise: float = DEFAULT_MEASUREMENT_NOISE,
) -> np.ndarray:
    """Reference: filterpy KalmanFilter forward pass only; filtered positions (T, 2)."""
    return _filterpy_forward(z, dt, process_noise, measurement_noise)[1][:, :2, 0]


def valid_segments(valid: np.ndarray) -> list[tuple[int, int]]:
    """Half-open [start, stop) index ranges of the contiguous True runs of a (T,) bool mask."""
    v = np.concatenate([[False], np.asarray(valid, dtype=bool), [False]])
    edges = np.flatnonzero(v[1:] != v[:-1])
    return list(zip(edges[0::2].tolist(), edges[1::2].tolist()))


def smooth_track(
    xy: np.ndarray,  # (T, 2) positions, m; values at invalid steps are left as they are
    valid: np.ndarray,  # (T,) bool
    dt: float = 0.5,  # s between steps
    *,
    process_noise: float = DEFAULT_PROCESS_NOISE,  # m/s², white-acceleration std
    measurement_noise: float = DEFAULT_MEASUREMENT_NOISE,  # m, position std
    enabled: bool = True,
) -> np.ndarray:
    """RTS-smoothed copy of xy, each contiguous valid segment on its own; length-1 segments unchanged."""
    xy = np.asarray(xy, dtype=np.float64)
    if not enabled:
        return xy
    out = xy.copy()
    for a, b in valid_segments(valid):
        if b - a >= 2:
            S = smoother_matrix(b - a, float(dt), float(process_noise), float(measurement_noise))
            out[a:b] = S @ xy[a:b]  # (n, n) @ (n, 2)
    return out


def filter_track(
    xy: np.ndarray,  # (T, 2) positions, m; values at invalid steps are left as they are
    valid: np.ndarray,  # (T,) bool
    dt: float = 0.5,  # s between steps
    *,
    process_noise: float = DEFAULT_PROCESS_NOISE,  # m/s², white-acceleration std
    measurement_noise: float = DEFAULT_MEASUREMENT_NOISE,  # m, position std
) -> np.ndarray:
    """Causal copy of xy: forward Kalman-filtered positions, each contiguous valid segment on its own.

    Row k depends only on the observations of its segment at steps <= k (an online tracker's estimate).
    """
    xy = np.asarray(xy, dtype=np.float64)
    out = xy.copy()
    for a, b in valid_segments(valid):
        M = filter_matrix(b - a, float(dt), float(process_noise), float(measurement_noise))
        out[a:b] = M @ xy[a:b]  # (n, n) lower triangular @ (n, 2)
    return out


INPUT_MODES: Final[tuple[str, ...]] = ("filter", "none", "track")
LEAKY_INPUT_MODES: Final[frozenset[str]] = frozenset({"track"})


def input_positions(xy: np.ndarray, valid: np.ndarray, dt: float, mode: str = "filter", **noise) -> np.ndarray:
    """The positions every model input is made of (MTPP samples, physics baselines, Trajectron++, Predictor).

    mode "filter" (default): forward Kalman filter, causal; "none": the raw annotations, causal;
    "track": RTS over the whole track, the paper-literal reading, which LEAKS THE FUTURE into the inputs.
    """
    if mode == "filter":
        return filter_track(xy, valid, dt, **noise)
    if mode == "none":
        return np.asarray(xy, dtype=np.float64)
    if mode == "track":
        return smooth_track(xy, valid, dt, **noise)
    raise ValueError(f"smoothing mode must be one of {INPUT_MODES}, got {mode!r}")
