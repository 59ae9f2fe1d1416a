"""Reference trajectories for tracking (section 4.2): hold, waypoints, line, circle.

Each is a callable ``t -> (x_d, y_d, z_d, psi_d, vx_d, vy_d, vz_d)``: the setpoint and its
velocity (which the controller feeds forward as a velocity error).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

State = tuple[float, float, float, float, float, float, float]


@dataclass(frozen=True)
class Hold:
    x: float
    y: float
    z: float
    psi: float = 0.0

    def __call__(self, t: float) -> State:
        return (self.x, self.y, self.z, self.psi, 0.0, 0.0, 0.0)


@dataclass(frozen=True)
class Waypoints:
    """Straight segments between points at a constant speed, from time ``start``; holds
    the first point before and the last one after."""

    points: tuple[tuple[float, float, float], ...]
    speed: float
    start: float = 0.0
    psi: float = 0.0

    def __post_init__(self):
        if len(self.points) < 1:
            raise ValueError("waypoints need at least one point")
        if not self.speed > 0:
            raise ValueError(f"speed must be positive, got {self.speed}")
        times = [self.start]
        for a, b in zip(self.points, self.points[1:], strict=False):
            times.append(times[-1] + math.dist(a, b) / self.speed)
        object.__setattr__(self, "_times", tuple(times))

    @property
    def end_time(self) -> float:
        return self._times[-1]

    def __call__(self, t: float) -> State:
        pts, times = self.points, self._times
        if t <= times[0] or len(pts) == 1:
            return (*pts[0], self.psi, 0.0, 0.0, 0.0)
        for i in range(1, len(pts)):
            if t < times[i]:
                a, b = pts[i - 1], pts[i]
                dt = times[i] - times[i - 1]
                f = (t - times[i - 1]) / dt
                v = tuple((b[j] - a[j]) / dt for j in range(3))
                return (*(a[j] + f * (b[j] - a[j]) for j in range(3)), self.psi, *v)
        return (*pts[-1], self.psi, 0.0, 0.0, 0.0)


def Line(start_point: Sequence[float], end_point: Sequence[float], speed: float,
         start: float = 0.0, psi: float = 0.0) -> Waypoints:
    """A straight line from one point to another at constant speed."""
    return Waypoints((tuple(start_point), tuple(end_point)), speed, start, psi)


@dataclass(frozen=True)
class Circle:
    """A horizontal circle at height z, one turn per ``period`` seconds, counter-clockwise
    seen from above, from time ``start`` (held at its first point before)."""

    center: tuple[float, float]
    radius: float
    z: float
    period: float
    start: float = 0.0
    psi: float = 0.0

    def __call__(self, t: float) -> State:
        w = 2.0 * math.pi / self.period
        tt = max(t - self.start, 0.0)
        moving = t > self.start
        a = w * tt
        cx, cy = self.center
        r = self.radius
        x, y = cx + r * math.cos(a), cy + r * math.sin(a)
        vx, vy = (-r * w * math.sin(a), r * w * math.cos(a)) if moving else (0.0, 0.0)
        return (x, y, self.z, self.psi, vx, vy, 0.0)
