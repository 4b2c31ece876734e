"""The raster plan: a plan's reachable points, the route planned once, measured in order.

:func:`raster_plan` is a generator of :mod:`app.plans.messages` that the run engine runs: the
route (skipping the points of a resumed session, in the settings' order or the motion order of
:func:`app.plans.ordering.order_points` from where the arms are), a warning naming the
unreachable points, the start document, the lamp on and ready, every point, then the lamp off
and the arms parked.
"""

from __future__ import annotations

from dataclasses import replace
from typing import TYPE_CHECKING, Any

from app.plans.check import Limits, check_plan
from app.plans.messages import (
    Axes,
    Checkpoint,
    Close,
    LampUp,
    Log,
    Measure,
    Open,
    PlanGenerator,
    Positions,
    Route,
)
from app.plans.model import Plan, PlanPoint
from app.plans.ordering import order_points
from drivers.base import check_lamp

if TYPE_CHECKING:
    from app.plans.settings import RunSettings


def arm_limits(limits: Limits, axes: tuple[str, ...]) -> Limits:
    """The limits of a goniometer with ``axes``: one without a tilt axis measures the
    plane theta = 90 deg only."""
    if "tilt" in axes:
        return limits
    return replace(limits, axes={**dict(limits.axes), "tilt": (90.0, 90.0)})


def lamp_ready(settings: RunSettings) -> PlanGenerator:
    """Switch the lamp on and wait for it; a lamp that is not ready fails the run
    (:func:`drivers.base.check_lamp`). Returns the lamp status."""
    st = yield LampUp(settings.lamp_intensity, settings.lamp_timeout_s)
    when = "after warm-up"
    if st.on and not st.ready and not st.fault:
        when = f"after warm-up ({settings.lamp_timeout_s:g} s)"
    check_lamp(st, when)
    return st


def unreachable_line(unreachable: list[tuple[PlanPoint, str]]) -> str:
    """The warning line naming the first unreachable points (the session keeps them all)."""
    first = "; ".join(
        f"#{p.index} ({p.theta_deg:g}, {p.phi_i_deg:g}, {p.phi_r_deg:g}): {r}"
        for p, r in unreachable[:3]
    )
    more = len(unreachable) - 3
    return f"{len(unreachable)} unreachable points not measured: {first}" + (
        f"; and {more} more (see /entry/plan/reason)" if more > 0 else ""
    )


def raster_plan(plan: Plan, settings: RunSettings) -> PlanGenerator:
    """Every reachable point of ``plan`` not in ``settings.skip`` (see the module docstring).
    Returns the number of points measured."""
    s = settings
    axes = yield Axes()
    limits = arm_limits(s.limits, tuple(axes))
    check = check_plan(plan, limits)
    skip = set(s.skip)
    todo = [p for p in check.reachable if p.index not in skip]
    if s.order is not None:
        by_index = {p.index: p for p in todo}
        route = [by_index[i] for i in dict.fromkeys(s.order) if i in by_index]
    else:
        start: Any = yield Positions()
        route = list(order_points(todo, s.motion, limits, start=start).points)
    if check.unreachable:
        yield Log(unreachable_line(check.unreachable), "warning")
    skipped = len(check.reachable) - len(todo)
    yield Route(route)
    yield Open(plan.name, plan.to_toml(), len(plan), len(route), bool(s.skip))
    yield Checkpoint()  # an abort given while the run was prepared ends it here
    if route:
        lamp = yield from lamp_ready(s)
        yield Log(
            f"lamp ready, output {lamp.output:.3f}; {len(route)} points to measure"
            + (f", {skipped} already done" if skipped else "")
        )
    for p in route:
        yield Checkpoint()
        yield Measure(p)
    yield Close()
    return len(route)
