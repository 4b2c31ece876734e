"""The servo motion model: trapezoidal velocity profiles, as a Dynamixel X-series servo runs them
in velocity-based profile mode (Drive Mode bit 2 = 0).

Shared by the emulated servo (so the emulator moves as the real one does) and the planner (so the
dry run's ETA and the point ordering use the same physics). Units: degrees, seconds.
"""

from __future__ import annotations

import numpy as np

#: Profile Velocity unit: 0.229 rev/min, in degrees per second of the servo shaft.
VELOCITY_UNIT_DEG_S = 0.229 * 360.0 / 60.0
#: Profile Acceleration unit: 214.577 rev/min², in degrees per second² of the servo shaft.
ACCEL_UNIT_DEG_S2 = 214.577 * 360.0 / 3600.0


def move_time(distance_deg, velocity_deg_s, accel_deg_s2):
    """Duration (s) of a rest-to-rest move of ``distance_deg`` (array-like, sign ignored).

    Trapezoid: accelerate at ``a`` to ``v``, cruise, decelerate. When the distance is shorter than
    v²/a the peak velocity is never reached and the profile is a triangle, t = 2·sqrt(d/a).
    ``velocity_deg_s`` or ``accel_deg_s2`` of ``inf`` mean "unlimited" (profile value 0 on the
    servo); the servo then still has a finite top speed, which callers pass as ``velocity_deg_s``.
    """
    d = np.abs(np.asarray(distance_deg, dtype=float))
    v = float(velocity_deg_s)
    a = float(accel_deg_s2)
    if not v > 0:
        raise ValueError("velocity must be positive")
    if not a > 0:
        raise ValueError("acceleration must be positive")
    if np.isinf(a):
        return d / v
    d_ramp = v * v / a  # distance spent accelerating and decelerating at full profile
    triangle = 2.0 * np.sqrt(d / a)
    trapezoid = d / v + v / a
    return np.where(d < d_ramp, triangle, trapezoid)


def position_at(t, distance_deg: float, velocity_deg_s: float, accel_deg_s2: float):
    """Signed displacement (deg) at time ``t`` (s, array-like) since the start of the move."""
    t = np.clip(np.asarray(t, dtype=float), 0.0, None)
    d = abs(float(distance_deg))
    sign = 1.0 if distance_deg >= 0 else -1.0
    v = float(velocity_deg_s)
    a = float(accel_deg_s2)
    if np.isinf(a):
        return sign * np.minimum(v * t, d)
    if d < v * v / a:
        v = np.sqrt(d * a)  # peak of the triangle
    t_acc = v / a
    t_total = float(move_time(d, velocity_deg_s, accel_deg_s2))
    s_acc = 0.5 * a * np.minimum(t, t_acc) ** 2
    s_cruise = v * np.clip(t - t_acc, 0.0, max(t_total - 2 * t_acc, 0.0))
    t_dec = np.clip(t - (t_total - t_acc), 0.0, t_acc)
    s_dec = v * t_dec - 0.5 * a * t_dec**2
    s = np.where(t >= t_total, d, s_acc + s_cruise + s_dec)
    return sign * s


def simultaneous_move_time(distances_deg, velocities_deg_s, accels_deg_s2) -> float:
    """A move of several axes started together lasts as long as its slowest axis."""
    times = [
        float(move_time(d, v, a))
        for d, v, a in zip(distances_deg, velocities_deg_s, accels_deg_s2, strict=True)
    ]
    return max(times, default=0.0)
