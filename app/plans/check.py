"""Checks of a plan, before any motion: pure functions of small dataclasses.

- :func:`check_plan` — every point against the soft limits (per axis, degrees) and the arm
  separation (|phi_i − phi_r| ≥ ``min_separation_deg``); unreachable points are *listed* with a
  reason each, never dropped silently.
- move costs and route times from the servo motion model (drivers/motion.py): a move starts all
  axes together and lasts as long as its slowest axis; each point then costs ``settle_s`` +
  ``integration_s``. The dry run that uses them is :mod:`app.plans.dryrun`.

Axis names follow drivers/base.py: ``light`` = phi_i, ``detector`` = phi_r, ``tilt`` = theta.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from app.plans.model import Plan, PlanPoint
from drivers.goniometer_path import AxisMove, difference_range
from drivers.motion import move_time

#: Which axis carries which angle of a plan point.
AXIS_OF = {"tilt": "theta_deg", "light": "phi_i_deg", "detector": "phi_r_deg"}
AXES: tuple[str, ...] = ("tilt", "light", "detector")


def _default_limits() -> dict[str, tuple[float, float]]:
    return {"tilt": (0.0, 180.0), "light": (5.0, 175.0), "detector": (5.0, 175.0)}


@dataclass(frozen=True)
class Limits:
    """Soft limits (degrees, inclusive) per axis and the minimum arm separation (degrees).

    An axis missing from ``axes`` is unlimited.
    """

    axes: Mapping[str, tuple[float, float]] = field(default_factory=_default_limits)
    min_separation_deg: float = 6.0


@dataclass(frozen=True)
class AxisMotion:
    """Profile of one axis: velocity (deg/s) and acceleration (deg/s²), drivers/motion.py."""

    velocity_deg_s: float
    accel_deg_s2: float


def _default_axis_motion() -> dict[str, AxisMotion]:
    return {
        "tilt": AxisMotion(30.0, 60.0),
        "light": AxisMotion(60.0, 120.0),
        "detector": AxisMotion(60.0, 120.0),
    }


@dataclass(frozen=True)
class MotionParams:
    """Motion model of the instrument for the ETA and the ordering.

    ``settle_s``: wait after each move (s); ``integration_s``: detector time per point (s);
    ``overhead_s``: any fixed per-point cost (bus round trips, lamp readback), s.
    """

    axes: Mapping[str, AxisMotion] = field(default_factory=_default_axis_motion)
    settle_s: float = 0.2
    integration_s: float = 0.1
    overhead_s: float = 0.0

    @property
    def per_point_s(self) -> float:
        return self.settle_s + self.integration_s + self.overhead_s


def point_targets(p: PlanPoint) -> dict[str, float]:
    """The axis targets (degrees) of a plan point."""
    return {"tilt": p.theta_deg, "light": p.phi_i_deg, "detector": p.phi_r_deg}


def point_reasons(p: PlanPoint, limits: Limits) -> list[str]:
    """Why ``p`` cannot be measured (empty when it can)."""
    reasons = []
    for axis, value in point_targets(p).items():
        lim = limits.axes.get(axis)
        if lim is not None and not lim[0] <= value <= lim[1]:
            reasons.append(f"{axis} {value:g} deg outside soft limits [{lim[0]:g}, {lim[1]:g}]")
    sep = abs(p.phi_i_deg - p.phi_r_deg)
    if sep < limits.min_separation_deg:
        reasons.append(f"arm separation {sep:g} deg < minimum {limits.min_separation_deg:g} deg")
    return reasons


@dataclass(frozen=True)
class PlanCheck:
    """Result of :func:`check_plan`: reachable points and (point, reason) for the others."""

    reachable: tuple[PlanPoint, ...]
    unreachable: tuple[tuple[PlanPoint, str], ...]

    @property
    def total(self) -> int:
        return len(self.reachable) + len(self.unreachable)


def check_plan(points: Plan | Iterable[PlanPoint], limits: Limits) -> PlanCheck:
    """Split a plan's points into reachable ones and unreachable ones with a reason each."""
    pts = points.points if isinstance(points, Plan) else tuple(points)
    ok, bad = [], []
    for p in pts:
        r = point_reasons(p, limits)
        if r:
            bad.append((p, "; ".join(r)))
        else:
            ok.append(p)
    return PlanCheck(tuple(ok), tuple(bad))


def coords(points: Sequence[PlanPoint]) -> np.ndarray:
    """(n, 3) array of axis targets in :data:`AXES` order (tilt, light, detector), degrees."""
    return np.array([(p.theta_deg, p.phi_i_deg, p.phi_r_deg) for p in points], dtype=float).reshape(
        -1, 3
    )


def move_costs(a: np.ndarray, b: np.ndarray, motion: MotionParams) -> np.ndarray:
    """Duration (s) of the moves a[k] → b[k] ((n, 3) arrays in :data:`AXES` order): the slowest
    axis of each simultaneous move."""
    a = np.atleast_2d(a)
    b = np.atleast_2d(b)
    t = np.zeros(np.broadcast_shapes(a.shape, b.shape)[:-1])
    for j, axis in enumerate(AXES):
        m = motion.axes.get(axis)
        d = np.abs(b[..., j] - a[..., j])
        if m is None:
            continue
        t = np.maximum(t, move_time(d, m.velocity_deg_s, m.accel_deg_s2))
    return t


def move_crosses(a: np.ndarray, b: np.ndarray, limits: Limits, motion: MotionParams) -> np.ndarray:
    """True where the move a[k] → b[k] ((n, 3) arrays, :data:`AXES` order) would bring the arms
    closer than the minimum separation, or through each other, at some moment — each arm on its
    own trapezoid, solved exactly (drivers/goniometer_path.py)."""
    a = np.atleast_2d(a)
    b = np.atleast_2d(b)
    sep0 = a[:, 1] - a[:, 2]
    sep1 = b[:, 1] - b[:, 2]
    bad = (
        (np.sign(sep0) != np.sign(sep1))
        | (np.abs(sep1) < limits.min_separation_deg)
        | (np.abs(sep0) < limits.min_separation_deg)
    )
    ml, md = motion.axes.get("light"), motion.axes.get("detector")
    if ml is None or md is None or ml == md:
        return bad  # identical profiles: the separation changes monotonically along the move
    for k in np.flatnonzero(~bad):
        lo, hi, _ = difference_range(
            AxisMove(float(a[k, 1]), float(b[k, 1]), ml.velocity_deg_s, ml.accel_deg_s2),
            AxisMove(float(a[k, 2]), float(b[k, 2]), md.velocity_deg_s, md.accel_deg_s2),
        )
        m = limits.min_separation_deg - 1e-9
        if not (lo >= m or hi <= -m):
            bad[k] = True
    return bad


def route_time(
    route: Sequence[PlanPoint], motion: MotionParams, start: Mapping[str, float] | None = None
) -> tuple[float, dict[str, float]]:
    """Total move time (s) and travel per axis (degrees) of visiting ``route`` in order,
    starting from ``start`` (axis → degrees; default: the first point, i.e. no first move)."""
    c = coords(route)
    if len(c) == 0:
        return 0.0, {a: 0.0 for a in AXES}
    if start is not None:
        first = np.array([start.get(a, c[0, j]) for j, a in enumerate(AXES)], dtype=float)
        c = np.vstack([first, c])
    d = np.abs(np.diff(c, axis=0))
    t = float(move_costs(c[:-1], c[1:], motion).sum())
    return t, {a: float(d[:, j].sum()) for j, a in enumerate(AXES)}


def model_remaining(
    route: Sequence[PlanPoint], motion: MotionParams, settle_s: float
) -> np.ndarray:
    """Model seconds left before point k of ``route`` (k = 0..n; the last is 0): per point the
    motion model's ``per_point_s`` with its settle replaced by the run's ``settle_s`` (s), and
    the move to it from the point before."""
    n = len(route)
    c = coords(route)
    per = np.full(n, motion.per_point_s - motion.settle_s + settle_s)
    if n > 1:
        per[1:] += move_costs(c[:-1], c[1:], motion)
    return np.concatenate([np.cumsum(per[::-1])[::-1], [0.0]])


def format_duration(seconds: float) -> str:
    """``1 h 02 min``, ``3 min 05 s`` or ``12.3 s``."""
    s = float(seconds)
    if s >= 3600:
        return f"{int(s // 3600)} h {int(s % 3600 // 60):02d} min"
    if s >= 60:
        return f"{int(s // 60)} min {int(s % 60):02d} s"
    return f"{s:.1f} s"
