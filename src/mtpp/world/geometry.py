"""Arcline geometry for the synthetic world: straight and circular primitives, offsets, clipping, sampling.

A path is a list of `Prim` (straight or constant-curvature arc) chained end to start, exactly the model
of the nuScenes map expansion `arcline_path_3`, so a path can be written as arcline records without loss.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

STRAIGHT_RADIUS = 999.999  # m, what the real maps write for straight arcline paths


def wrap(angle: float | np.ndarray) -> float | np.ndarray:
    """Angle(s) wrapped to [-pi, pi)."""
    return (angle + math.pi) % (2 * math.pi) - math.pi


@dataclass(frozen=True)
class Prim:
    """One primitive: start pose, turn sign (0 straight, +1 left/CCW, -1 right/CW), radius and length."""

    x: float  # m
    y: float  # m
    yaw: float  # rad CCW from +x
    sign: int
    radius: float  # m (ignored when sign == 0)
    length: float  # m

    def poses(self, t: np.ndarray) -> np.ndarray:
        """(N, 3) poses (x, y, yaw) at arc lengths t (N,) in [0, length]."""
        t = np.asarray(t, dtype=np.float64)
        if self.sign == 0:
            x = self.x + t * math.cos(self.yaw)
            y = self.y + t * math.sin(self.yaw)
            yaw = np.full_like(t, self.yaw)
        else:
            yaw = self.yaw + self.sign * t / self.radius
            x = self.x + self.sign * self.radius * (np.sin(yaw) - math.sin(self.yaw))
            y = self.y - self.sign * self.radius * (np.cos(yaw) - math.cos(self.yaw))
        return np.stack([x, y, yaw], axis=-1)

    def end(self) -> tuple[float, float, float]:
        x, y, yaw = self.poses(np.array([self.length]))[0]
        return float(x), float(y), float(yaw)

    @property
    def curvature(self) -> float:
        return 0.0 if self.sign == 0 else self.sign / self.radius


def path_length(prims: list[Prim]) -> float:
    return float(sum(p.length for p in prims))


def chain(x: float, y: float, yaw: float, specs: list[tuple[int, float, float]]) -> list[Prim]:
    """Chain primitives from a start pose; specs = [(sign, radius, length)], zero lengths dropped."""
    out: list[Prim] = []
    for sign, radius, length in specs:
        if length <= 1e-9:
            continue
        p = Prim(x, y, yaw, int(sign), float(radius), float(length))
        out.append(p)
        x, y, yaw = p.end()
    return out


def connect(
    x0: float, y0: float, yaw0: float, x1: float, y1: float, yaw1: float, max_tangent: float = math.inf
) -> list[Prim]:
    """Straight-arc-straight path from pose 0 to pose 1 (their heading rays must meet ahead of pose 0).

    The arc is tangent to both rays; its tangent length is min(distance to the meeting point on each side,
    max_tangent). Aligned poses (same heading, on one line) give a single straight.
    """
    dtheta = float(wrap(yaw1 - yaw0))
    if abs(dtheta) < 1e-9:
        length = (x1 - x0) * math.cos(yaw0) + (y1 - y0) * math.sin(yaw0)
        return chain(x0, y0, yaw0, [(0, STRAIGHT_RADIUS, length)])
    u0 = np.array([math.cos(yaw0), math.sin(yaw0)])
    u1 = np.array([math.cos(yaw1), math.sin(yaw1)])
    a, b = np.linalg.solve(np.stack([u0, u1], axis=1), np.array([x1 - x0, y1 - y0]))
    if a <= 0 or b <= 0:
        raise ValueError(f"connect: heading rays do not meet ahead (a={a:.2f}, b={b:.2f})")
    t = min(a, b, max_tangent)
    radius = t / math.tan(abs(dtheta) / 2)
    sign = 1 if dtheta > 0 else -1
    return chain(
        x0, y0, yaw0, [(0, STRAIGHT_RADIUS, a - t), (sign, radius, radius * abs(dtheta)), (0, STRAIGHT_RADIUS, b - t)]
    )


def reverse(prims: list[Prim]) -> list[Prim]:
    """The same curve travelled backwards (left arcs become right arcs)."""
    x, y, yaw = prims[-1].end()
    return chain(x, y, yaw + math.pi, [(-p.sign, p.radius, p.length) for p in reversed(prims)])


def offset(prims: list[Prim], d: float) -> list[Prim]:
    """Parallel curve at lateral offset d (m, left positive); arcs keep their angle, radius becomes R - sign*d."""
    out = []
    for p in prims:
        nx, ny = -math.sin(p.yaw), math.cos(p.yaw)
        if p.sign == 0:
            out.append(Prim(p.x + d * nx, p.y + d * ny, p.yaw, 0, p.radius, p.length))
        else:
            radius = p.radius - p.sign * d
            if radius <= 0.5:
                raise ValueError(f"offset {d} m exceeds arc radius {p.radius} m")
            out.append(Prim(p.x + d * nx, p.y + d * ny, p.yaw, p.sign, radius, p.length * radius / p.radius))
    return out


def clip(prims: list[Prim], a: float, b: float) -> list[Prim]:
    """The part of the path between arc lengths a < b (m)."""
    out, s0 = [], 0.0
    for p in prims:
        lo, hi = max(a, s0), min(b, s0 + p.length)
        if hi - lo > 1e-9:
            x, y, yaw = p.poses(np.array([lo - s0]))[0]
            out.append(Prim(float(x), float(y), float(yaw), p.sign, p.radius, hi - lo))
        s0 += p.length
    return out


def sample(prims: list[Prim], step: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Uniform samples along the path: s (N,) m, poses (N, 3) with continuous (unwrapped) yaw, curvature (N,).

    The spacing is length / (N - 1) <= step; curvature is that of the primitive the sample falls in.
    """
    total = path_length(prims)
    n = max(int(math.ceil(total / step)) + 1, 2)
    s = np.linspace(0.0, total, n)
    poses = np.zeros((n, 3))
    kappa = np.zeros(n)
    edges = np.cumsum([0.0] + [p.length for p in prims])
    idx = np.clip(np.searchsorted(edges, s, side="right") - 1, 0, len(prims) - 1)
    for i, p in enumerate(prims):
        m = idx == i
        poses[m] = p.poses(s[m] - edges[i])
        kappa[m] = p.curvature
    poses[:, 2] = np.unwrap(poses[:, 2])
    return s, poses, kappa


def arcline_records(prims: list[Prim]) -> list[dict]:
    """nuScenes `arcline_path_3` records for a path (one per primitive)."""
    recs = []
    for p in prims:
        ex, ey, eyaw = p.end()
        if p.sign == 0:
            shape, radius, seg = "LSR", STRAIGHT_RADIUS, [0.0, p.length, 0.0]
        else:
            shape, radius, seg = ("LSL" if p.sign > 0 else "RSR"), p.radius, [p.length, 0.0, 0.0]
        recs.append(
            {
                "start_pose": [p.x, p.y, float(wrap(p.yaw))],
                "end_pose": [ex, ey, float(wrap(eyaw))],
                "shape": shape,
                "radius": float(radius),
                "segment_length": seg,
            }
        )
    return recs
