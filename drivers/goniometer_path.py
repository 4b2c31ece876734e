"""The arm-separation rule along a simultaneous move, solved exactly.

Each axis runs its own rest-to-rest trapezoid (:mod:`drivers.motion`), all started together. The
difference of two axes' angles is then piecewise quadratic in time, with breaks where either axis
ends its acceleration, starts its deceleration or stops. Its extremes are at those breaks or at a
vertex inside a piece, so evaluating the profile there gives the exact minimum and maximum of
the difference over the whole move (no sampling error). :func:`trapezoid_position` is a scalar,
pure-Python copy of :func:`drivers.motion.position_at` (the numpy version costs ~25 µs a call;
the tests check that both agree).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from drivers.motion import move_time


@dataclass(frozen=True)
class AxisMove:
    """One axis's move in its own units: start and end angle (deg), velocity (deg/s) and
    acceleration (deg/s², ``inf`` = unlimited) of its profile."""

    start: float
    end: float
    velocity: float
    accel: float

    @property
    def duration(self) -> float:
        return float(move_time(self.end - self.start, self.velocity, self.accel))

    def breaks(self) -> list[float]:
        d = abs(self.end - self.start)
        if d == 0.0:
            return [0.0]
        t_total = self.duration
        if math.isinf(self.accel):
            return [0.0, t_total]
        v_peak = min(self.velocity, math.sqrt(d * self.accel))
        t_acc = v_peak / self.accel
        return [0.0, t_acc, max(t_total - t_acc, t_acc), t_total]

    def at(self, t: float) -> float:
        if self.end == self.start:
            return self.start
        return self.start + trapezoid_position(t, self.end - self.start, self.velocity, self.accel)


def trapezoid_position(t: float, distance: float, velocity: float, accel: float) -> float:
    """Signed displacement (deg) at ``t`` (s) of a rest-to-rest trapezoid over ``distance`` (deg)
    with top ``velocity`` (deg/s) and ``accel`` (deg/s², ``inf`` = unlimited)."""
    d = abs(distance)
    sign = 1.0 if distance >= 0 else -1.0
    if t <= 0.0 or d == 0.0:
        return 0.0
    if math.isinf(accel):
        return sign * min(velocity * t, d)
    v = velocity
    if d < v * v / accel:
        v = math.sqrt(d * accel)  # triangle
        t_total = 2.0 * v / accel
    else:
        t_total = d / v + v / accel
    if t >= t_total:
        return sign * d
    t_acc = v / accel
    if t <= t_acc:
        s = 0.5 * accel * t * t
    elif t <= t_total - t_acc:
        s = 0.5 * accel * t_acc * t_acc + v * (t - t_acc)
    else:
        td = t_total - t
        s = d - 0.5 * accel * td * td
    return sign * s


def difference_range(a: AxisMove, b: AxisMove) -> tuple[float, float, float]:
    """(min, max, time of the min |a − b|) of ``a(t) − b(t)`` over the whole joint move."""
    times = sorted(set(a.breaks() + b.breaks()))
    candidates = list(times)
    for t0, t1 in zip(times[:-1], times[1:], strict=False):
        h = t1 - t0
        if h <= 0.0:
            continue
        f0 = a.at(t0) - b.at(t0)
        fm = a.at(t0 + h / 2) - b.at(t0 + h / 2)
        f1 = a.at(t1) - b.at(t1)
        c2 = 2.0 * (f1 - 2.0 * fm + f0) / (h * h)
        c1 = (f1 - f0) / h - c2 * h
        if c2 != 0.0:
            s = -c1 / (2.0 * c2)
            if 0.0 < s < h:
                candidates.append(t0 + s)
    values = [(a.at(t) - b.at(t), t) for t in candidates]
    lo = min(v for v, _ in values)
    hi = max(v for v, _ in values)
    t_close = min(values, key=lambda vt: abs(vt[0]))[1]
    return lo, hi, t_close
