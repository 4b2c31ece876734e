"""The dry run of a plan: what a run in a given order would do, before any motion.

Here, not in :mod:`app.plans.check`, because it orders the points (:mod:`app.plans.ordering`),
which itself uses the checks: check ← ordering ← dry run, no cycle.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass

from app.plans.check import (
    Limits,
    MotionParams,
    check_plan,
    coords,
    format_duration,
    move_crosses,
    route_time,
)
from app.plans.model import Plan, PlanPoint
from app.plans.ordering import order_points


@dataclass(frozen=True)
class DryRun:
    """What a run of the plan in a given order would do, before any motion.

    ``motion_deg``: total travel per axis (degrees); ``move_s``: total move time (s);
    ``eta_s``: moves + per-point settle/integration/overhead (s); ``side_changes``: moves in the
    route where the arms would have to pass each other (a goniometer whose arms cannot pass
    refuses them: run each side as its own plan).
    """

    points: int
    reachable: int
    unreachable: tuple[tuple[PlanPoint, str], ...]
    skipped: int
    motion_deg: dict[str, float]
    move_s: float
    eta_s: float
    side_changes: int

    def summary(self) -> str:
        motion = ", ".join(f"{k} {v:.0f} deg" for k, v in self.motion_deg.items())
        text = (
            f"{self.points} points, {self.reachable} reachable, {len(self.unreachable)} "
            f"unreachable, {self.skipped} already done; motion: {motion}; "
            f"ETA {format_duration(self.eta_s)}"
        )
        if self.side_changes:
            text += f"; {self.side_changes} side change(s) where the arms must pass each other"
        return text


def dry_run(
    plan: Plan,
    limits: Limits,
    motion: MotionParams,
    *,
    order: Sequence[int] | None = None,
    skip: Iterable[int] = (),
    start: Mapping[str, float] | None = None,
) -> DryRun:
    """Dry run of ``plan``: the reachable points not in ``skip``, visited in ``order`` (plan
    indices; default: the optimised order of :func:`app.plans.ordering.order_points`)."""
    check = check_plan(plan, limits)
    skip_set = set(skip)
    todo = [p for p in check.reachable if p.index not in skip_set]
    if order is None:
        route = order_points(todo, motion, limits, start=start).points
    else:
        by_index = {p.index: p for p in todo}
        route = [by_index[i] for i in order if i in by_index]
    move_s, travel = route_time(route, motion, start)
    c = coords(route)
    crossings = int(move_crosses(c[:-1], c[1:], limits, motion).sum()) if len(c) > 1 else 0
    return DryRun(
        points=check.total,
        reachable=len(check.reachable),
        unreachable=check.unreachable,
        skipped=len(check.reachable) - len(todo),
        motion_deg=travel,
        move_s=move_s,
        eta_s=move_s + len(route) * motion.per_point_s,
        side_changes=crossings,
    )
