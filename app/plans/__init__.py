"""Measurement plans: the model (points in canonical order), TOML files, checks and dry run."""

from app.plans.check import (
    AXES,
    AxisMotion,
    DryRun,
    Limits,
    MotionParams,
    PlanCheck,
    check_plan,
    dry_run,
    format_duration,
    move_costs,
    move_crosses,
    point_reasons,
    point_targets,
    route_time,
)
from app.plans.loader import BUILTIN_PLANS, load_plan, parse_plan, plan_from_dict, resolve_plan
from app.plans.model import (
    PLANNED_DTYPE,
    GridSweep,
    HalfVectorSweep,
    Plan,
    PlanPoint,
    PointsSweep,
    grid_values,
    paper_plan,
    points_plan,
)

__all__ = [
    "AXES", "AxisMotion", "BUILTIN_PLANS", "DryRun", "GridSweep", "HalfVectorSweep", "Limits",
    "MotionParams", "PLANNED_DTYPE", "Plan", "PlanCheck", "PlanPoint", "PointsSweep",
    "check_plan", "dry_run", "format_duration", "grid_values", "load_plan", "move_costs",
    "move_crosses", "paper_plan", "parse_plan", "plan_from_dict", "point_reasons",
    "point_targets", "points_plan", "resolve_plan", "route_time",
]
