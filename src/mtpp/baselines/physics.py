"""Physics baselines: extrapolate each history with a kinematic model (CV, CA, CTRV, Kalman CV).

All functions take histories (B, H, 2) in any frame (m), oldest first, history[:, -1] the current
position, sampled every dt s, and return the next `steps` positions (B, steps, 2) in the same frame.
Histories must be finite (trim or pad invalid steps beforehand); too-short histories fall back to
the simpler model (H = 1: stand still; H = 2: constant velocity).
"""

from __future__ import annotations

import numpy as np

from mtpp.data.smoothing import DEFAULT_MEASUREMENT_NOISE, DEFAULT_PROCESS_NOISE, cv_filter_batch


def _check(history: np.ndarray) -> np.ndarray:
    h = np.asarray(history, dtype=np.float64)
    if h.ndim != 3 or h.shape[-1] != 2 or h.shape[1] < 1:
        raise ValueError(f"history must be (B, H >= 1, 2), got {h.shape}")
    return h


def _times(steps: int, dt: float) -> np.ndarray:
    return dt * np.arange(1, steps + 1, dtype=np.float64)  # (steps,) s ahead


def constant_velocity(history: np.ndarray, steps: int = 12, dt: float = 0.5) -> np.ndarray:
    """Last displacement repeated: (B, steps, 2)."""
    h = _check(history)
    v = (h[:, -1] - h[:, -2]) / dt if h.shape[1] >= 2 else np.zeros_like(h[:, -1])  # (B, 2) m/s
    return h[:, -1, None] + v[:, None] * _times(steps, dt)[None, :, None]


def constant_acceleration(history: np.ndarray, steps: int = 12, dt: float = 0.5) -> np.ndarray:
    """Quadratic through the last 3 points: exact for constant acceleration, (B, steps, 2)."""
    h = _check(history)
    if h.shape[1] < 3:
        return constant_velocity(h, steps, dt)
    a = (h[:, -1] - 2 * h[:, -2] + h[:, -3]) / dt**2  # (B, 2) m/s²
    v = (h[:, -1] - h[:, -2]) / dt + a * dt / 2  # (B, 2) m/s at the current step
    t = _times(steps, dt)[None, :, None]  # (1, steps, 1)
    return h[:, -1, None] + v[:, None] * t + 0.5 * a[:, None] * t**2


def ctrv(
    history: np.ndarray,
    steps: int = 12,
    dt: float = 0.5,
    min_speed: float = 0.5,  # m/s: below this on either of the last two steps the turn rate is 0
) -> np.ndarray:
    """Constant turn rate and velocity from the last 3 points: exact for uniform circular motion.

    The last two chords give the heading rate w (their heading change / dt) and the chord length c;
    on a circle every future step is a chord of the same length turned by w dt more, so
    p_k = p_{k-1} + c (cos th_k, sin th_k), th_k = th_last_chord + k w dt. w = 0 gives CV.
    """
    h = _check(history)
    if h.shape[1] < 3:
        return constant_velocity(h, steps, dt)
    d1 = h[:, -2] - h[:, -3]  # (B, 2) m, previous chord
    d2 = h[:, -1] - h[:, -2]  # (B, 2) m, last chord
    c = np.linalg.norm(d2, axis=-1)  # (B,) m
    th1 = np.arctan2(d1[:, 1], d1[:, 0])
    th2 = np.arctan2(d2[:, 1], d2[:, 0])  # (B,) rad
    dth = np.angle(np.exp(1j * (th2 - th1)))  # (B,) rad, wrapped to (-pi, pi]
    slow = (np.linalg.norm(d1, axis=-1) < min_speed * dt) | (c < min_speed * dt)
    dth = np.where(slow, 0.0, dth)  # w dt
    k = np.arange(1, steps + 1, dtype=np.float64)  # (steps,)
    th = th2[:, None] + k[None, :] * dth[:, None]  # (B, steps) rad
    step = c[:, None, None] * np.stack([np.cos(th), np.sin(th)], axis=-1)  # (B, steps, 2) m
    return h[:, -1, None] + np.cumsum(step, axis=1)


def kalman_prediction(
    history: np.ndarray,
    steps: int = 12,
    dt: float = 0.5,
    process_noise: float = DEFAULT_PROCESS_NOISE,  # m/s², white-acceleration std
    measurement_noise: float = DEFAULT_MEASUREMENT_NOISE,  # m, position std
) -> np.ndarray:
    """Constant-velocity Kalman filter over the history (smoothing module's model), then predicted.

    Batched: x and y of all B histories share the covariances, so one numpy pass filters them all
    (equal to the filterpy KalmanFilter, see tests). Returns the predicted means (B, steps, 2).
    """
    h = _check(history)
    B, H, _ = h.shape
    if H < 2:
        return constant_velocity(h, steps, dt)
    z = h.transpose(1, 0, 2).reshape(H, B * 2)  # (H, B*2): columns x0, y0, x1, y1, ...
    means, _, _, _ = cv_filter_batch(z, dt, process_noise, measurement_noise)
    pos, vel = means[-1, 0], means[-1, 1]  # (B*2,) m, m/s at the current step
    t = _times(steps, dt)  # (steps,)
    pred = pos[None, :] + vel[None, :] * t[:, None]  # (steps, B*2)
    return pred.reshape(steps, B, 2).transpose(1, 0, 2)
