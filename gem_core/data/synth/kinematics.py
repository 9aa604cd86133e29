"""Kinematics of the synthetic world: the road centreline, speed profiles, the ego and lane-following agents.

Everything lives in the world ("global") frame: x, y on the ground plane (metres), z up, yaw about +z
(radians, 0 = +x). Times are seconds from the start of the scene.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


class Centreline:
    """An arc-length parametrised planar curve (the road's centre), built from straights and arcs.

    Args:
        segments: sequence of (length m, curvature 1/m); curvature 0 = straight, > 0 turns left.
        start_s: arc length of the first point (negative values let the road start behind the ego).
        step: sampling step, metres.
    """

    def __init__(self, segments: list[tuple[float, float]], start_s: float = 0.0, step: float = 0.25) -> None:
        s_list, h_list = [0.0], [0.0]
        for length, curvature in segments:
            n = max(1, int(np.ceil(length / step)))
            ds = length / n
            for _ in range(n):
                h_list.append(h_list[-1] + curvature * ds)
                s_list.append(s_list[-1] + ds)
        s = np.asarray(s_list)
        h = np.asarray(h_list)
        # Integrate with the midpoint heading (exact for arcs up to O(ds²)).
        mid = 0.5 * (h[1:] + h[:-1])
        ds = np.diff(s)
        x = np.concatenate([[0.0], np.cumsum(ds * np.cos(mid))])
        y = np.concatenate([[0.0], np.cumsum(ds * np.sin(mid))])
        self.s = s + start_s
        self.x, self.y, self.heading = x, y, h
        # Shift so that s = 0 is the world origin.
        x0, y0, h0 = self._interp(np.array([0.0]))
        c, sn = np.cos(-h0[0]), np.sin(-h0[0])
        dx, dy = self.x - x0[0], self.y - y0[0]
        self.x, self.y = c * dx - sn * dy, sn * dx + c * dy
        self.heading = self.heading - h0[0]

    @property
    def s_range(self) -> tuple[float, float]:
        return float(self.s[0]), float(self.s[-1])

    def _interp(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return np.interp(s, self.s, self.x), np.interp(s, self.s, self.y), np.interp(s, self.s, self.heading)

    def pose(self, s: np.ndarray | float, offset: np.ndarray | float = 0.0) -> np.ndarray:
        """[..., 3] (x, y, heading) at arc length ``s`` and lateral ``offset`` (m, + = left of the direction)."""
        s = np.asarray(s, dtype=np.float64)
        x, y, h = self._interp(s)
        off = np.asarray(offset, dtype=np.float64)
        return np.stack([x - off * np.sin(h), y + off * np.cos(h), h], axis=-1)

    def polyline(self, offset: float = 0.0) -> np.ndarray:
        """[P, 2] the sampled curve shifted by ``offset`` metres to the left."""
        return self.pose(self.s, offset)[:, :2]


@dataclass(frozen=True)
class SpeedProfile:
    """Piecewise-constant acceleration speed profile v(t) ≥ 0, integrated to arc length s(t).

    Attributes:
        times: [M + 1] knot times, s (first 0).
        accelerations: [M] m/s² on each interval.
        v0: initial speed, m/s.
    """

    times: tuple[float, ...]
    accelerations: tuple[float, ...]
    v0: float

    def _tables(self, t_end: float, dt: float = 0.005) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        t = np.arange(0.0, t_end + dt, dt)
        knots = np.asarray(self.times)
        acc = np.asarray(self.accelerations + (0.0,))
        a = acc[np.clip(np.searchsorted(knots, t, side="right") - 1, 0, len(acc) - 1)]
        v = np.empty_like(t)
        v[0] = self.v0
        for i in range(1, len(t)):  # clamp at 0: vehicles stop, they do not reverse
            v[i] = max(0.0, v[i - 1] + a[i - 1] * dt)
        s = np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * dt)])
        return t, v, s

    def table(self, t_end: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Sampled (t, v, s) up to t_end (5 ms step)."""
        return self._tables(t_end)


class EgoTrajectory:
    """The ego: follows the centreline at a constant lateral offset with a speed profile.

    Args:
        centreline: the road.
        lane_offset: lateral offset, m (negative = right lane in right-hand traffic).
        profile: the speed profile.
        duration: seconds covered.
    """

    def __init__(self, centreline: Centreline, lane_offset: float, profile: SpeedProfile, duration: float) -> None:
        self.centreline = centreline
        self.lane_offset = lane_offset
        self.profile = profile
        self.duration = duration
        self._t, self._v, self._s = profile.table(duration + 1.0)

    def arc_length(self, t: np.ndarray | float) -> np.ndarray:
        return np.interp(t, self._t, self._s)

    def speed(self, t: np.ndarray | float) -> np.ndarray:
        return np.interp(t, self._t, self._v)

    def pose(self, t: np.ndarray | float) -> np.ndarray:
        """[..., 3] (x, y, yaw) in the world at time t (s)."""
        return self.centreline.pose(self.arc_length(t), self.lane_offset)


@dataclass(frozen=True)
class LaneAgent:
    """A box moving along the road at constant speed and lateral offset (cars, bikes, pedestrians).

    Attributes:
        label: Occ3D class index.
        size: (length, width, height) m.
        offset: lateral offset from the centreline, m (+ = left).
        s0: arc length at t = 0, m.
        speed: m/s along the centreline (≥ 0).
        direction: +1 travels with increasing s, -1 against it.
        colour: RGB 0..255 used by the renderer.
    """

    label: int
    size: tuple[float, float, float]
    offset: float
    s0: float
    speed: float
    direction: int
    colour: tuple[int, int, int]

    def arc_length(self, t: np.ndarray | float) -> np.ndarray:
        return self.s0 + self.direction * self.speed * np.asarray(t, dtype=np.float64)

    def pose(self, centreline: Centreline, t: np.ndarray | float) -> np.ndarray:
        """[..., 3] (x, y, yaw) at time t; yaw faces the travel direction."""
        p = centreline.pose(self.arc_length(t), self.offset)
        if self.direction < 0:
            p[..., 2] = p[..., 2] + np.pi
        return p

    def velocity(self, centreline: Centreline, t: np.ndarray | float, dt: float = 1e-3) -> np.ndarray:
        """[..., 2] world-frame velocity (m/s) by central differences of `pose`."""
        t = np.asarray(t, dtype=np.float64)
        return (self.pose(centreline, t + dt)[..., :2] - self.pose(centreline, t - dt)[..., :2]) / (2 * dt)


__all__ = ["Centreline", "SpeedProfile", "EgoTrajectory", "LaneAgent"]
