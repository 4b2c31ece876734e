"""Point ordering that minimises motion time.

A move starts all axes together and lasts as long as its slowest axis (a Chebyshev-like cost in
time, drivers/motion.py). The arms may never pass each other: the sign of phi_i − phi_r must not
change along a move. So the points are split into groups of one plane tilt and one *side*
(phi_i < phi_r: ``lower``, phi_i > phi_r: ``upper``); the groups are visited one after another
(all planes of the lower side, then the upper side with the planes in reverse), and a route only
changes side once, where the two halves meet — the one move a goniometer whose arms cannot pass
refuses (``Ordering.side_changes`` counts such moves; plans with ``sides = "lower"`` have none).

Inside a group: a serpentine over the half-vector sweeps (h ascending, phi_i alternately up and
down — on the regular grid nearly every move is then one step of one or both arms), improved by
2-opt and or-opt moves over k-nearest-neighbour candidate lists. Deterministic, and about a
second for a 1° paper plan (~14,000 points).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from app.plans.check import (
    AXES,
    Limits,
    MotionParams,
    coords,
    move_costs,
    move_crosses,
    route_time,
)
from app.plans.model import PlanPoint


@dataclass(frozen=True)
class Ordering:
    """A route through a set of points: ``points`` in visiting order, with its move time (s),
    that of the naive raster of the same points (s), and how many moves change side."""

    points: tuple[PlanPoint, ...]
    move_s: float
    raster_move_s: float
    side_changes: int

    @property
    def order(self) -> np.ndarray:
        """Plan indices in visiting order."""
        return np.array([p.index for p in self.points], dtype=np.int64)

    @property
    def gain(self) -> float:
        """Fraction of the raster's move time saved (0.4 = 40 % less time moving)."""
        return 1.0 - self.move_s / self.raster_move_s if self.raster_move_s > 0 else 0.0


def _side(p: PlanPoint) -> int:
    return p.side


def _groups(points: Sequence[PlanPoint]) -> list[list[PlanPoint]]:
    """Points grouped by side then plane: lower side with theta ascending, then the rest with
    theta descending (so the tilt does not fly back), diagonal points last."""
    by: dict[tuple[int, float], list[PlanPoint]] = {}
    for p in points:
        by.setdefault((_side(p), p.theta_deg), []).append(p)
    thetas = sorted({p.theta_deg for p in points})
    out = []
    for k, side in enumerate((-1, 1, 0)):
        seq = thetas if k % 2 == 0 else thetas[::-1]
        out += [by[(side, t)] for t in seq if (side, t) in by]
    return out


def raster(points: Sequence[PlanPoint]) -> list[PlanPoint]:
    """The naive raster: per group, phi_i outer and phi_r inner, both ascending (with flyback)."""
    route: list[PlanPoint] = []
    for g in _groups(points):
        route += sorted(g, key=lambda p: (p.phi_i_deg, p.phi_r_deg))
    return route


def serpentine(group: Sequence[PlanPoint]) -> list[PlanPoint]:
    """Half-vector sweeps in ascending h, phi_i alternately ascending and descending."""
    sweeps: dict[float, list[PlanPoint]] = {}
    for p in group:
        sweeps.setdefault(round(p.h_deg, 9), []).append(p)
    route: list[PlanPoint] = []
    for k, h in enumerate(sorted(sweeps)):
        s = sorted(sweeps[h], key=lambda p: p.phi_i_deg, reverse=bool(k % 2))
        route += s
    return route


class _Cost:
    """Move time between points i and j (pure Python: the inner loop of the improvement)."""

    def __init__(self, xyz: np.ndarray, motion: MotionParams) -> None:
        self.x = [tuple(map(float, r)) for r in xyz]
        self.params = []
        for axis in AXES:
            m = motion.axes.get(axis)
            if m is None:
                self.params.append(None)
            else:
                v, a = float(m.velocity_deg_s), float(m.accel_deg_s2)
                self.params.append((v, a, v * v / a if math.isfinite(a) else 0.0))

    def __call__(self, i: int, j: int) -> float:
        xi, xj = self.x[i], self.x[j]
        worst = 0.0
        for k in range(3):
            pk = self.params[k]
            if pk is None:
                continue
            d = abs(xi[k] - xj[k])
            if d == 0.0:
                continue
            v, a, ramp = pk
            if not math.isfinite(a):
                t = d / v
            elif d < ramp:
                t = 2.0 * math.sqrt(d / a)
            else:
                t = d / v + v / a
            if t > worst:
                worst = t
        return worst


def _improve(
    tour: list[int],
    cost: _Cost,
    xyz: np.ndarray,
    motion: MotionParams,
    fixed_start: bool,
    k: int = 8,
    max_rounds: int = 4,
) -> list[int]:
    """2-opt and or-opt (one point relocated) on an open path, over k-nearest candidates."""
    n = len(tour)
    if n < 4:
        return tour
    scale = np.array(
        [1.0 / motion.axes[a].velocity_deg_s if a in motion.axes else 0.0 for a in AXES]
    )
    tree = cKDTree(xyz * scale)
    _, nbrs = tree.query(xyz * scale, k=min(k + 1, n), p=np.inf)
    nbrs = nbrs.tolist()
    pos = [0] * n
    for i, node in enumerate(tour):
        pos[node] = i
    eps = 1e-9

    def edge(i: int) -> float:  # cost of the edge from position i to i+1 (0 past the end)
        return cost(tour[i], tour[i + 1]) if i + 1 < n else 0.0

    first = 1 if fixed_start else 0
    for _ in range(max_rounds):
        improved = False
        for a in range(n):
            i = pos[a]
            for c in nbrs[a][1:]:
                i = pos[a]
                j = pos[c]
                # 2-opt making a and c adjacent: edges (p, p+1) and (q, q+1) → (p, q), (p+1, q+1)
                if j > i + 1:
                    p, q = i, j
                elif j < i - 1:
                    p, q = j - 1, i - 1
                else:
                    continue
                if p < first - 1 or (p < 0 and fixed_start):
                    continue
                old = (edge(p) if p >= 0 else 0.0) + edge(q)
                new_pq = cost(tour[p], tour[q]) if p >= 0 else 0.0
                new = new_pq + (cost(tour[p + 1], tour[q + 1]) if q + 1 < n else 0.0)
                if new < old - eps:
                    tour[p + 1 : q + 1] = tour[p + 1 : q + 1][::-1]
                    for m in range(p + 1, q + 1):
                        pos[tour[m]] = m
                    improved = True
            # or-opt: move a between c and one of c's tour neighbours
            i = pos[a]
            if i < first:
                continue
            prev_a = tour[i - 1] if i > 0 else None
            next_a = tour[i + 1] if i + 1 < n else None
            removed = (cost(prev_a, a) if prev_a is not None else 0.0) + (
                cost(a, next_a) if next_a is not None else 0.0
            )
            if prev_a is not None and next_a is not None:
                removed -= cost(prev_a, next_a)
            best_gain, best_u = eps, None
            for c in nbrs[a][1:]:
                j = pos[c]
                for u, w in ((j - 1, j), (j, j + 1)):
                    if u == i or w == i or u < first - 1 or (u < 0 and fixed_start):
                        continue
                    if u < 0:
                        added = cost(a, tour[w])
                    elif w >= n:
                        added = cost(tour[u], a)
                    else:
                        added = cost(tour[u], a) + cost(a, tour[w]) - cost(tour[u], tour[w])
                    if removed - added > best_gain:
                        best_gain, best_u = removed - added, u
            if best_u is not None:
                u = best_u
                del tour[i]
                insert_at = u + 1 if u < i else u
                tour.insert(insert_at, a)
                lo, hi = min(i, insert_at), max(i, insert_at)
                for m in range(lo, hi + 1):
                    pos[tour[m]] = m
                improved = True
        if not improved:
            break
    return tour


def order_points(
    points: Sequence[PlanPoint],
    motion: MotionParams,
    limits: Limits | None = None,
    *,
    start: Mapping[str, float] | None = None,
    improve: bool = True,
) -> Ordering:
    """An ordering of ``points`` that keeps the arms from passing each other within a side and
    minimises total move time; ``start`` (axis → degrees) is where the arms are before the run."""
    limits = limits or Limits()
    pts = list(points)
    route: list[PlanPoint] = []
    for g in _groups(pts):
        seq = serpentine(g)
        if improve and len(seq) > 3:
            # the group's entry point is fixed by where the previous group ended
            prev = route[-1] if route else None
            anchor = None
            if prev is not None:
                anchor = (prev.theta_deg, prev.phi_i_deg, prev.phi_r_deg)
            elif start is not None:
                anchor = tuple(start.get(a, np.nan) for a in AXES)
            seq = _orient(seq, anchor, motion)
            xyz = coords(seq)
            fixed = anchor is not None and not any(math.isnan(v) for v in anchor)
            if fixed:
                xyz = np.vstack([np.array(anchor, dtype=float), xyz])
            cost = _Cost(xyz, motion)
            tour = _improve(list(range(len(xyz))), cost, xyz, motion, fixed_start=fixed)
            if fixed:
                tour = [t - 1 for t in tour if t != 0]
            seq = [seq[t] for t in tour]
        route += seq
    move_s, _ = route_time(route, motion, start)
    raster_s, _ = route_time(raster(pts), motion, start)
    c = coords(route)
    changes = int(move_crosses(c[:-1], c[1:], limits, motion).sum()) if len(c) > 1 else 0
    return Ordering(tuple(route), move_s, raster_s, changes)


def _orient(seq: list[PlanPoint], anchor, motion: MotionParams) -> list[PlanPoint]:
    """Reverse ``seq`` if its far end is closer (in move time) to ``anchor``."""
    if anchor is None or any(math.isnan(v) for v in anchor):
        return seq
    a = np.array(anchor, dtype=float)
    ends = coords([seq[0], seq[-1]])
    t0, t1 = move_costs(np.vstack([a, a]), ends, motion)
    return seq[::-1] if t1 < t0 else seq
