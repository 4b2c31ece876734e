"""Measurement plans: which (theta, phi_i, phi_r) points to visit, in a stable canonical order.

Angles in degrees, docs/conventions.md §1 and §3. A plan is a list of *sweeps*; its points are the
sweeps' points one after another, and a point's ``index`` is its position in that canonical order.
The index is the point's stable id: sessions store it, and ``--resume`` skips indices already
measured, so the canonical order of a plan must never depend on limits, motion or ordering.

Sweeps:
- :class:`HalfVectorSweep` — the method's in-plane sweeps (theta_i = theta_r = theta): on the grid
  phi = s, 2s, … < 180, one sweep a half vector h = (phi_i + phi_r)/2 on the s/2 grid, phi_i
  increasing, phi_r = 2h − phi_i. ``sides`` picks the pairs with phi_i < phi_r (``"lower"``: the
  light arm on the low-phi side), phi_i > phi_r (``"upper"``) or all pairs (``"both"``, which also
  holds the never-reachable phi_i = phi_r diagonal). By reciprocity V(phi_i, phi_r) =
  V(phi_r, phi_i), so one side already holds every half vector.
- :class:`GridSweep` — every (phi_i, phi_r) of two explicit value lists, per theta.
- :class:`PointsSweep` — an explicit list of (theta, phi_i, phi_r).
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from functools import cached_property
from typing import Literal

import numpy as np

Side = Literal["lower", "upper", "both"]
SIDES: tuple[str, ...] = ("lower", "upper", "both")

#: dtype of the planned point table (also the layout of /entry/plan in a session file).
PLANNED_DTYPE = np.dtype(
    [("index", "<i8"), ("theta_deg", "<f8"), ("phi_i_deg", "<f8"), ("phi_r_deg", "<f8")]
)


@dataclass(frozen=True)
class PlanPoint:
    """One point of a plan: its canonical index and its angles (degrees)."""

    index: int
    theta_deg: float
    phi_i_deg: float
    phi_r_deg: float

    @property
    def h_deg(self) -> float:
        """In-plane half-vector angle (phi_i + phi_r)/2, degrees."""
        return 0.5 * (self.phi_i_deg + self.phi_r_deg)

    @property
    def side(self) -> int:
        """-1 when phi_i < phi_r, +1 when phi_i > phi_r, 0 on the diagonal (arms coincide)."""
        d = self.phi_i_deg - self.phi_r_deg
        return 0 if d == 0 else (1 if d > 0 else -1)


def grid_values(step_deg: float) -> np.ndarray:
    """The in-plane grid phi = s, 2s, … < 180 (degrees), docs/conventions.md §3."""
    if not (step_deg > 0 and math.isfinite(step_deg)):
        raise ValueError(f"step must be a positive number of degrees, not {step_deg!r}")
    n = math.ceil(180.0 / step_deg - 1e-9) - 1
    return np.round(np.arange(1, n + 1) * step_deg, 9)


@dataclass(frozen=True)
class HalfVectorSweep:
    """In-plane half-vector sweeps on the step-``step_deg`` grid for each theta in ``thetas_deg``.

    ``h_min_deg``/``h_max_deg`` (inclusive) restrict the half vectors swept.
    """

    thetas_deg: tuple[float, ...]
    step_deg: float
    sides: Side = "lower"
    h_min_deg: float = 0.0
    h_max_deg: float = 180.0

    kind = "half-vector"

    def triples(self) -> Iterator[tuple[float, float, float]]:
        phi = grid_values(self.step_deg)
        n = len(phi)
        for theta in self.thetas_deg:
            for m in range(2, 2 * n + 1):  # a + b = m, h = m·s/2
                h = m * self.step_deg / 2.0
                if h < self.h_min_deg - 1e-9 or h > self.h_max_deg + 1e-9:
                    continue
                for a in range(max(1, m - n), min(n, m - 1) + 1):
                    b = m - a
                    if (self.sides == "lower" and a >= b) or (self.sides == "upper" and a <= b):
                        continue
                    yield float(theta), float(phi[a - 1]), float(phi[b - 1])


@dataclass(frozen=True)
class GridSweep:
    """Every (phi_i, phi_r) of ``phi_i_deg`` × ``phi_r_deg`` (phi_i outer), for each theta."""

    thetas_deg: tuple[float, ...]
    phi_i_deg: tuple[float, ...]
    phi_r_deg: tuple[float, ...]

    kind = "grid"

    def triples(self) -> Iterator[tuple[float, float, float]]:
        for theta in self.thetas_deg:
            for pi in self.phi_i_deg:
                for pr in self.phi_r_deg:
                    yield float(theta), float(pi), float(pr)

    @property
    def step_deg(self) -> float:
        values = sorted(set(self.phi_i_deg) | set(self.phi_r_deg))
        steps = np.diff(values)
        return float(steps.min()) if len(steps) else math.nan


@dataclass(frozen=True)
class PointsSweep:
    """An explicit list of (theta, phi_i, phi_r) triples, degrees."""

    points: tuple[tuple[float, float, float], ...]

    kind = "points"

    def triples(self) -> Iterator[tuple[float, float, float]]:
        for t, pi, pr in self.points:
            yield float(t), float(pi), float(pr)

    @property
    def thetas_deg(self) -> tuple[float, ...]:
        return tuple(dict.fromkeys(p[0] for p in self.points))

    step_deg = math.nan


Sweep = HalfVectorSweep | GridSweep | PointsSweep


@dataclass(frozen=True)
class AdaptiveSettings:
    """An adaptive plan's rules (app/plans/adaptive.py): the plan's sweeps are the candidate grid,
    of which the adaptive planner measures only what the estimate needs.

    ``target``: every vertex's standard uncertainty below this fraction of the profile width
    (0.005 = 0.5 %); ``max_points``: point budget (None: none); ``max_minutes``: instrument-time
    budget (minutes from the start of the run; None: none); ``sweep_every``: the spacing of a
    half-vector sweep's first pass, in grid steps; ``batch_points``: points chosen per batch by
    the estimate-driven rules.
    """

    target: float = 0.005
    max_points: int | None = None
    max_minutes: float | None = None
    sweep_every: int = 3
    batch_points: int = 12

    def to_toml_lines(self) -> list[str]:
        lines = ["", "[adaptive]", f"target = {_num(self.target)}"]
        if self.max_points is not None:
            lines.append(f"max_points = {int(self.max_points)}")
        if self.max_minutes is not None:
            lines.append(f"max_minutes = {_num(self.max_minutes)}")
        lines.append(f"sweep_every = {int(self.sweep_every)}")
        lines.append(f"batch_points = {int(self.batch_points)}")
        return lines


@dataclass(frozen=True)
class Plan:
    """A named list of sweeps. ``source`` says where it came from (a file path or ``built-in``)."""

    name: str
    sweeps: tuple[Sweep, ...]
    description: str = ""
    source: str = "built-in"
    #: set for an adaptive plan: the sweeps are its candidate grid (app/plans/adaptive.py)
    adaptive: AdaptiveSettings | None = None

    def __iter__(self) -> Iterator[PlanPoint]:
        """The plan as a generator of points in canonical order (the Bluesky model)."""
        index = 0
        for sweep in self.sweeps:
            for theta, pi, pr in sweep.triples():
                yield PlanPoint(index, theta, pi, pr)
                index += 1

    @cached_property
    def points(self) -> tuple[PlanPoint, ...]:
        """Every point up front (the dry run and the ordering need the whole list)."""
        return tuple(iter(self))

    def __len__(self) -> int:
        return len(self.points)

    def table(self) -> np.ndarray:
        """The planned points as a structured array of :data:`PLANNED_DTYPE`."""
        pts = self.points
        out = np.empty(len(pts), dtype=PLANNED_DTYPE)
        if pts:
            arr = np.array([(p.index, p.theta_deg, p.phi_i_deg, p.phi_r_deg) for p in pts])
            out["index"] = arr[:, 0].astype(np.int64)
            out["theta_deg"] = arr[:, 1]
            out["phi_i_deg"] = arr[:, 2]
            out["phi_r_deg"] = arr[:, 3]
        return out

    @property
    def thetas_deg(self) -> tuple[float, ...]:
        """The plane tilts, in first-use order."""
        seen: dict[float, None] = {}
        for s in self.sweeps:
            for t in s.thetas_deg:
                seen[float(t)] = None
        return tuple(seen)

    @property
    def step_deg(self) -> float:
        """The finest grid step of the plan's sweeps (NaN for explicit point lists only)."""
        steps = [s.step_deg for s in self.sweeps if not math.isnan(s.step_deg)]
        return float(min(steps)) if steps else math.nan

    def to_toml(self) -> str:
        """The plan as TOML text that :func:`app.plans.loader.parse_plan` reads back."""
        lines = [f"name = {_q(self.name)}"]
        if self.description:
            lines.append(f"description = {_q(self.description)}")
        for s in self.sweeps:
            lines += ["", "[[sweep]]", f'kind = "{s.kind}"']
            if isinstance(s, HalfVectorSweep):
                lines.append(f"theta_deg = {_list(s.thetas_deg)}")
                lines.append(f"step_deg = {_num(s.step_deg)}")
                lines.append(f'sides = "{s.sides}"')
                if s.h_min_deg != 0.0:
                    lines.append(f"h_min_deg = {_num(s.h_min_deg)}")
                if s.h_max_deg != 180.0:
                    lines.append(f"h_max_deg = {_num(s.h_max_deg)}")
            elif isinstance(s, GridSweep):
                lines.append(f"theta_deg = {_list(s.thetas_deg)}")
                lines.append(f"phi_i_deg = {_list(s.phi_i_deg)}")
                lines.append(f"phi_r_deg = {_list(s.phi_r_deg)}")
            else:
                rows = ", ".join(_list(p) for p in s.points)
                lines.append(f"points = [{rows}]")
        if self.adaptive is not None:
            lines += self.adaptive.to_toml_lines()
        return "\n".join(lines) + "\n"


def paper_plan(step_deg: float = 1.0, theta_deg: float = 90.0, sides: Side = "lower") -> Plan:
    """The built-in ``paper`` plan: one plane (theta = 90°), every half vector, grid step
    ``step_deg``, one side (phi_i < phi_r by default)."""
    return Plan(
        name="paper",
        sweeps=(HalfVectorSweep((float(theta_deg),), float(step_deg), sides),),
        description=f"One plane (theta = {theta_deg:g} deg), all half vectors, step "
        f"{step_deg:g} deg, {sides} side",
    )


def adaptive_plan(
    step_deg: float = 1.0,
    thetas_deg: Sequence[float] = (90.0,),
    settings: AdaptiveSettings | None = None,
) -> Plan:
    """The built-in ``adaptive`` plan: the candidate grid of the ``paper`` plan (every half
    vector, phi_i < phi_r, step ``step_deg``) on each plane of ``thetas_deg``, of which the
    adaptive planner measures only what the estimate needs (app/plans/adaptive.py)."""
    thetas = tuple(float(t) for t in thetas_deg)
    return Plan(
        name="adaptive",
        sweeps=(HalfVectorSweep(thetas, float(step_deg), "lower"),),
        description=f"Adaptive: survey, half-vector sweeps above the noise, shadow edges and "
        f"estimate-driven points on the {step_deg:g} deg grid, planes "
        + ", ".join(f"{t:g}" for t in thetas),
        adaptive=settings or AdaptiveSettings(),
    )


def points_plan(name: str, points: Sequence[tuple[float, float, float]]) -> Plan:
    """A plan from an explicit list of (theta, phi_i, phi_r) triples (degrees)."""
    return Plan(name=name, sweeps=(PointsSweep(tuple(tuple(map(float, p)) for p in points)),))


def _q(text: str) -> str:
    return '"' + text.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n") + '"'


def _num(x: float) -> str:
    return repr(float(x))


def _list(values: Sequence[float]) -> str:
    return "[" + ", ".join(_num(v) for v in values) + "]"
