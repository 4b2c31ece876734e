"""The adaptive plan: measure only what the estimate needs (issue 16).

An adaptive plan (:class:`app.plans.model.AdaptiveSettings` on a :class:`Plan`) keeps the plan's
half-vector grid as its *candidate grid*: every point keeps its canonical index, and the
:class:`AdaptivePlanner` chooses which of them to measure, one **batch** at a time, from what has
been measured so far (the Bluesky model of a plan that reads back). The run engine measures each
batch in motion order (:func:`app.plans.ordering.order_points`), then asks for the next.

Rules, per plane theta (planes in the plan's order), each applied when the one before has nothing
left to do:

1. **survey** — one point per half-vector bin, the reachable pair nearest retro-reflection
   (phi_r = phi_i + the minimum arm separation, or one step more for the other parity). From the
   second plane on the survey is **seeded** with the sweeps of the bins of the facets of the
   plane before's estimate (its final estimator's; "seed from plane …").
2. **sweep h=…** — every bin whose survey (or any) value is above the noise gets a coarse sweep
   (every ``sweep_every`` grid steps along phi_i, and both ends).
3. **edge bisect h=… between phi_i a and b** — along each swept bin, an interval between two
   measured neighbours whose V differ by more than the noise is bisected, down to one grid step:
   the shadow edges (where the grazing lines of eqs. 13–14 begin, change occluder and end) are
   located, the flat parts are not sampled densely.
4. **estimate-driven** — the estimator (:func:`estimation.estimator.estimate_profile`) runs on
   the plane's V, then, in this order: **fill** — no join reproduces V (the swept bins where the
   model misses a measured point by > EDGE_SIGMA sigma), or a facet of the estimate no reachable
   pair sees whole (every swept bin): those bins are measured whole, within FILL_MAX_FRACTION;
   **disagreement of joins** — the joins that reproduce V and differ from the best by more than
   ``target`` in a vertex (and another order of the *estimated* facets with the same V within 2
   sigma at every reachable pair: the experiment's oracle run on the estimate) are weighed by
   the chi-square of their V's difference over the reachable pairs; where every reachable pair
   together reaches CHI2_DECIDE but the measured ones do not, the pairs where they differ most
   are measured; **model edge** — the estimate's own shadow edges (kinks of its model V along a
   bin) not yet bracketed by measured neighbours; **vertex uncertainty** — the points that
   shrink the worst vertex's uncertainty most **per second of motion** (a linearised least-
   squares covariance of the facet lengths and normals, updated point by point).
5. **plane done** — first the final estimator (``final_budget_s``, the one ``estimate
   SESSION.h5`` uses) has the last word (when it differs by more than the target, the plane goes
   on with it: rows tagged "[final estimate]"). Then: *target reached* (one join, every vertex's
   standard uncertainty below ``target`` × the width); *undecided* — joins more than the target
   apart that no measurement on the arms tells apart (chi-square over every reachable pair <
   CHI2_DECIDE; the report gives the pairs that would decide), or a facet of the estimate no
   reachable pair sees whole; *unconfirmed* (no join reproduces V even with the misfit bins
   measured whole); or *rough* (more faces than the join search takes: d(h) and V are measured
   to the noise along every face).

The run **stops** when every plane is done, or at the point budget (``max_points``) or the time
budget (``max_minutes`` of instrument time). Every decision — the point (index, angles) and the
reason — is a :class:`Decision`; plane-done and stop rows have index −1. The session stores them
(``/entry/adaptive``, docs/session-format.md) before the batch is measured.

**Deterministic.** The next batch is a function of the measured values of the points decided so
far and of the decisions (no clock, no random numbers; the estimator counts work), so
``acquire --resume`` after kill -9 first measures what the last recorded batch still lacks, then
continues with the same decisions an uninterrupted run would make on the same values. (The time
budget is the one rule that reads a clock.)

Angles in degrees; V per unit of the sample's length as the session stores it; uncertainties as a
fraction of the profile width.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from app.plans.check import (
    Limits,
    MotionParams,
    check_plan,
    coords,
    model_remaining,
    move_costs,
)
from app.plans.messages import (
    Axes,
    Checkpoint,
    Close,
    Decide,
    Elapsed,
    Estimate,
    Log,
    Measure,
    Open,
    PlanGenerator,
    Positions,
    Route,
)
from app.plans.model import AdaptiveSettings, Plan, PlanPoint
from estimation.adaptive_design import (
    EDGE_SIGMA,
    REL_GUESS,
    edge_differs,
    greedy_uncertainty_points,
    join_chi2,
    model_kinks,
    survey_noise_floor,
)
from estimation.adaptive_design import jacobian as _jacobian
from estimation.adaptive_design import same_profile as _same
from estimation.adaptive_design import vertex_covariance as _vertex_covariance
from estimation.adaptive_design import vertex_difference as _vertex_difference
from estimation.adaptive_design import vertex_stds as _vertex_stds

if TYPE_CHECKING:
    from app.plans.settings import RunSettings

#: The decision table's row layout (also /entry/adaptive in a session file).
DECISION_DTYPE = np.dtype(
    [
        ("batch", "<i8"),
        ("index", "<i8"),
        ("theta", "<f8"),
        ("phi_i", "<f8"),
        ("phi_r", "<f8"),
        ("uncertainty", "<f8"),
        ("reason", "S160"),
    ]
)

# REL_GUESS (relative noise of one V sample before the estimator has measured it), EDGE_SIGMA
# and EDGE_FRACTION (when two neighbours along a bin bracket a shadow edge) are
# estimation.adaptive_design's.
#: A bin holds a facet when its largest V is above this many sigma of the noise floor and this
#: fraction of the plane's largest V.
HOT_SIGMA = 5.0
HOT_FRACTION = 0.01
#: Joins "disagree" at a point where their V differ by more than this many sigma of one sample
#: (below 3: the raster tells such joins apart by many small differences, so they are measured
#: until the estimator keeps one join or none are left).
DISAGREE_SIGMA = 1.0
#: Two joins are told apart by the reachable pairs when the chi-square of their V's difference
#: (in units of one sample's noise) over those pairs reaches this (3 sigma together).
CHI2_DECIDE = 9.0
#: The bins measured whole (misfit, unseen facet) only while the plane's points decided stay
#: below this fraction of its reachable ones (the plan's point economy: <= 10 % of the raster).
FILL_MAX_FRACTION = 0.08
#: Faces above which the estimate is in the rough regime (the join search takes at most 16).
ROUGH_FACES = 16
#: facets shorter than this fraction of the width do not seed the next plane's survey
SEED_MIN_LENGTH = 0.01


@dataclass(frozen=True)
class Decision:
    """One row of the decision table: batch number (1, 2, …), the plan index (−1 for a
    plane-done or stop row), the angles (deg), the reason, and the worst vertex uncertainty
    (fraction of the width; NaN before the first estimate) when it was made."""

    batch: int
    index: int
    theta: float
    phi_i: float
    phi_r: float
    reason: str
    uncertainty: float = math.nan

    @property
    def is_point(self) -> bool:
        return self.index >= 0


def decisions_table(rows: Sequence[Decision]) -> np.ndarray:
    """The decisions as a structured array of :data:`DECISION_DTYPE`."""
    out = np.zeros(len(rows), DECISION_DTYPE)
    for k, d in enumerate(rows):
        out[k] = (
            d.batch, d.index, d.theta, d.phi_i, d.phi_r, d.uncertainty,
            d.reason.encode("utf-8")[:160],
        )  # fmt: skip
    return out


def decisions_from_table(table: np.ndarray) -> list[Decision]:
    """:func:`decisions_table` read back."""
    out = []
    for r in table:
        reason = r["reason"]
        reason = reason.decode("utf-8", "replace") if isinstance(reason, bytes) else str(reason)
        out.append(
            Decision(
                int(r["batch"]), int(r["index"]), float(r["theta"]), float(r["phi_i"]),
                float(r["phi_r"]), reason, float(r["uncertainty"]),
            )
        )  # fmt: skip
    return out


@dataclass
class PlaneStatus:
    """What the planner knows of one plane: its state (``survey``, ``sweeps``, ``estimate``,
    ``done``), the last estimate (:class:`estimation.estimator.Estimate` or None), the worst
    vertex uncertainty (fraction of the width), the joins that reproduce V, and why it is
    done: ``undecided`` (the reachable pairs cannot tell materially different answers apart),
    ``unconfirmed`` (no join reproduced V; the estimate is the closest)."""

    theta: float
    state: str = "survey"
    estimate: object = None
    uncertainty: float = math.nan
    vertex_std: np.ndarray | None = None
    reproducing: int = 0
    done_reason: str = ""
    undecided: bool = False
    #: no join reproduced V within the estimator's tolerance: the estimate is its closest
    unconfirmed: bool = False


@dataclass
class _Plane:
    theta: float
    cells: dict[tuple[int, int], int] = field(default_factory=dict)  # (i, j) -> plan index
    bins: dict[int, list[int]] = field(default_factory=dict)  # m -> indices, phi_i ascending


class AdaptivePlanner:
    """Chooses the next batch of an adaptive plan (see the module docstring).

    ``limits``: what the goniometer reaches (only reachable points are chosen); ``motion``: the
    motion model (the per-second rule and the projected time); ``noise_floor``: the absolute
    noise of one V sample from the calibration (dark noise through the reference; 0: from the
    data); ``estimate_budget_s``: the estimator's (counted-work) budget per estimate;
    ``final_budget_s``: the final estimator's, which has the last word before a plane is done
    (that of ``estimate SESSION.h5``; not above ``estimate_budget_s``: no final check).
    """

    def __init__(
        self,
        plan: Plan,
        limits: Limits | None = None,
        motion: MotionParams | None = None,
        *,
        noise_floor: float = 0.0,
        estimate_budget_s: float = 5.0,
        final_budget_s: float = 20.0,
    ) -> None:
        if plan.adaptive is None:
            raise ValueError(f"plan '{plan.name}' is not adaptive")
        self.plan = plan
        self.settings: AdaptiveSettings = plan.adaptive
        self.limits = limits or Limits()
        self.motion = motion or MotionParams()
        self.step = float(plan.step_deg)
        self.noise_floor = max(float(noise_floor), 0.0)
        self.estimate_budget_s = float(estimate_budget_s)
        self.final_budget_s = float(final_budget_s)
        self.points: dict[int, PlanPoint] = {p.index: p for p in plan.points}
        check = check_plan(plan, self.limits)
        self.reachable_count = len(check.reachable)
        self._planes: dict[float, _Plane] = {}
        for p in check.reachable:
            pl = self._planes.setdefault(p.theta_deg, _Plane(p.theta_deg))
            i, j = self._ij(p.phi_i_deg), self._ij(p.phi_r_deg)
            pl.cells[(i, j)] = p.index
            pl.bins.setdefault(i + j + 2, []).append(p.index)
        for pl in self._planes.values():
            for m in pl.bins:
                pl.bins[m].sort(key=lambda k: self.points[k].phi_i_deg)
        self.thetas = [t for t in plan.thetas_deg if t in self._planes]
        self.values: dict[int, float] = {}
        self.decisions: list[Decision] = []
        self._decided: set[int] = set()
        self._swept: set[tuple[float, int]] = set()
        self._surveyed: set[float] = set()
        self._done: dict[float, str] = {}
        #: planes whose estimates use the final budget (the final estimate overruled the
        #: planner's once; from the decisions' "[final estimate]" tag on resume)
        self._final_mode: set[float] = set()
        self.status: dict[float, PlaneStatus] = {t: PlaneStatus(t) for t in self.thetas}
        self.stop_reason: str = ""
        #: where the greedy uncertainty rule starts its motion costs: the last point decided
        #: (a function of the decisions alone, so that a resumed run, whose last batch the
        #: engine reorders from wherever the arms stopped, decides as the uninterrupted one)
        self.last_position: PlanPoint | None = None
        #: the last estimate and its inputs (theta, budget, observations so far): the same
        #: estimate asked for again (the final one that ends a plane, then seeds the next) is
        #: not made twice
        self._last_estimate: tuple[tuple[float, float, int], object] | None = None
        self._observed = 0
        #: estimates made by :meth:`next_batch` not yet taken by :meth:`take_estimates`
        self._new_estimates: list[tuple[float, object]] = []

    # ------------------------------------------------------------------ state
    def _ij(self, phi: float) -> int:
        return int(round(phi / self.step)) - 1

    @property
    def stopped(self) -> bool:
        return bool(self.stop_reason)

    @property
    def points_decided(self) -> int:
        return len(self._decided)

    def observe(self, index: int, value: float) -> None:
        """A measured point: its plan index and V (NaN when it did not count)."""
        self.values[int(index)] = float(value)
        self._observed += 1

    def preload(self, decisions: Iterable[Decision], points: np.ndarray | None = None) -> None:
        """A resumed session: its recorded decisions and point rows (``plan_index``, ``V``,
        ``status``), so the planner continues where the run stopped."""
        for d in decisions:
            self._record(d)
        if points is not None:
            for r in points:
                v = float(r["V"]) if int(r["status"]) == 0 else math.nan
                self.observe(int(r["plan_index"]), v)

    def pending(self) -> list[PlanPoint]:
        """Decided points not yet measured (after a resume: the rest of the last batch)."""
        return [
            self.points[d.index]
            for d in self.decisions
            if d.is_point and d.index not in self.values
        ]

    def _record(self, d: Decision) -> None:
        self.decisions.append(d)
        if d.is_point:
            self._decided.add(d.index)
            self.last_position = self.points.get(d.index, self.last_position)
            if d.reason.endswith("[final estimate]"):
                self._final_mode.add(d.theta)
            if d.reason.startswith("survey"):
                self._surveyed.add(d.theta)
            elif d.reason.startswith(("sweep", "seed")):
                p = self.points[d.index]
                self._swept.add((d.theta, self._ij(p.phi_i_deg) + self._ij(p.phi_r_deg) + 2))
        elif d.reason.startswith("plane"):
            self._done[d.theta] = d.reason
            st = self.status.get(d.theta)
            if st is not None:
                st.state, st.done_reason = "done", d.reason
                st.undecided = "undecided" in d.reason
                st.unconfirmed = "unconfirmed" in d.reason
        elif d.reason.startswith("stop"):
            self.stop_reason = d.reason

    def take_estimates(self) -> list[tuple[float, object]]:
        """The estimates (theta, Estimate) made since the last call (the engine publishes them)."""
        out, self._new_estimates = self._new_estimates, []
        return out

    # ------------------------------------------------------------------ the next batch
    def next_batch(self, elapsed_s: float = 0.0) -> list[Decision]:
        """The next batch's rows (recorded here too); a batch without points (only plane-done
        and stop rows) means the run is over (:attr:`stop_reason`)."""
        if self.stopped:
            return []
        batch = 1 + max((d.batch for d in self.decisions), default=0)
        out: list[Decision] = []
        s = self.settings
        left = None if s.max_points is None else s.max_points - len(self._decided)
        if left is not None and left <= 0:
            return self._stop(out, batch, f"stop: point budget reached ({s.max_points} points)")
        if s.max_minutes is not None and elapsed_s >= 60.0 * s.max_minutes:
            return self._stop(
                out, batch, f"stop: time budget reached ({s.max_minutes:g} min of instrument time)"
            )
        for theta in self.thetas:
            if theta in self._done:
                continue
            rows, done = self._plane_batch(theta, batch)
            if rows:
                if left is not None:
                    rows = rows[:left]
                for d in rows:
                    self._record(d)
                return out + rows
            done_row = Decision(batch, -1, theta, math.nan, math.nan, done,
                                self.status[theta].uncertainty)  # fmt: skip
            self._record(done_row)
            out.append(done_row)
        undecided = [t for t in self.thetas if self.status[t].undecided]
        why = "every plane done"
        if undecided:
            why += " (undecided: plane " + ", ".join(f"{t:g}" for t in undecided) + ")"
        return self._stop(out, batch, f"stop: {why}")

    def _stop(self, out: list[Decision], batch: int, reason: str) -> list[Decision]:
        worst = [st.uncertainty for st in self.status.values() if math.isfinite(st.uncertainty)]
        row = Decision(batch, -1, math.nan, math.nan, math.nan, reason,
                       max(worst) if worst else math.nan)  # fmt: skip
        self._record(row)
        return out + [row]

    def _row(self, batch: int, index: int, reason: str, theta: float) -> Decision:
        p = self.points[index]
        u = self.status[theta].uncertainty
        return Decision(batch, index, p.theta_deg, p.phi_i_deg, p.phi_r_deg, reason, u)

    def _plane_batch(self, theta: float, batch: int) -> tuple[list[Decision], str]:
        """This plane's next rows, or ([], why the plane is done)."""
        pl = self._planes[theta]
        st = self.status[theta]
        if theta not in self._surveyed:
            st.state = "survey"
            return self._survey(pl, batch), ""
        waiting = [k for k in self._decided if k not in self.values]
        if waiting:  # the caller measures a batch before asking again
            return [], "plane waits for its points"
        rows = self._sweeps(pl, batch)
        if rows:
            st.state = "sweeps"
            return rows, ""
        rows = self._edges(pl, batch)
        if rows:
            st.state = "sweeps"
            return rows, ""
        st.state = "estimate"
        return self._estimate_step(pl, batch)

    # ---- 1. survey
    def _survey(self, pl: _Plane, batch: int) -> list[Decision]:
        rows = []
        for m in sorted(pl.bins):
            k = pl.bins[m][-1]  # the largest phi_i: nearest retro-reflection
            rows.append(self._row(batch, k, f"survey h={m * self.step / 2:g}", pl.theta))
        k = self.thetas.index(pl.theta)
        if k > 0:  # seeded from the plane before: its estimate's facets' bins swept at once
            prev = self.thetas[k - 1]
            for m in self._seed_bins(prev):
                if m not in pl.bins:
                    continue
                reason = f"seed from plane {prev:g}: sweep h={m * self.step / 2:g}"
                for idx in self._coarse(pl.bins[m]):
                    if idx != pl.bins[m][-1]:
                        rows.append(self._row(batch, idx, reason, pl.theta))
        return rows

    def _seed_bins(self, theta: float) -> list[int]:
        """The half-vector bins of the facets of plane ``theta``'s estimate (facets of at least
        SEED_MIN_LENGTH of its width), from the final estimator on the plane's values (the one
        that has the last word before a plane is done; made again, with the same result, when
        a resumed run has not got it). With no profile: the bins the plane swept."""
        from estimation.errors import InputError
        from estimation.grid import half_vector_bin

        try:
            est = self.estimate(theta, max(self.final_budget_s, self.estimate_budget_s))
        except InputError:
            est = None
        prof = getattr(est, "profile", None)
        if prof is None or len(est.faces) > ROUGH_FACES:
            return sorted(mm for t, mm in self._swept if t == theta)
        keep = prof.lengths >= SEED_MIN_LENGTH * prof.width
        return sorted(set(half_vector_bin(prof.alpha_deg[keep], self.step).tolist()))

    # ---- noise
    def _floor(self, pl: _Plane) -> float:
        """The absolute noise of one sample: the calibration's, or from the survey's zeros."""
        vals = np.array([self.values.get(pl.bins[m][-1], math.nan) for m in pl.bins])
        return survey_noise_floor(vals[np.isfinite(vals)], self.noise_floor)

    def _bin_values(self, pl: _Plane, m: int) -> tuple[list[int], np.ndarray]:
        idx = [k for k in pl.bins[m] if k in self.values and math.isfinite(self.values[k])]
        return idx, np.array([self.values[k] for k in idx])

    def _hot_bins(self, pl: _Plane) -> list[int]:
        floor = self._floor(pl)
        tops = {}
        for m in pl.bins:
            _, v = self._bin_values(pl, m)
            if v.size:
                tops[m] = float(v.max())
        if not tops:
            return []
        top = max(tops.values())
        thr = max(HOT_SIGMA * floor, HOT_FRACTION * top)
        return sorted(m for m, v in tops.items() if v > thr)

    # ---- 2. sweeps
    def _coarse(self, idx: list[int]) -> list[int]:
        every = max(int(self.settings.sweep_every), 1)
        pick = idx[::every]
        if idx[-1] not in pick:
            pick.append(idx[-1])
        return pick

    def _sweeps(self, pl: _Plane, batch: int) -> list[Decision]:
        rows = []
        for m in self._hot_bins(pl):
            if (pl.theta, m) in self._swept:
                continue
            reason = f"sweep h={m * self.step / 2:g}"
            rows += [
                self._row(batch, k, reason, pl.theta)
                for k in self._coarse(pl.bins[m])
                if k not in self._decided
            ]
            self._swept.add((pl.theta, m))
        return rows

    # ---- 3. shadow edges
    def _edges(self, pl: _Plane, batch: int) -> list[Decision]:
        floor = self._floor(pl)
        rows = []
        for m in sorted(mm for t, mm in self._swept if t == pl.theta):
            order = pl.bins[m]
            pos = {k: n for n, k in enumerate(order)}
            idx, v = self._bin_values(pl, m)
            if v.size < 2:
                continue
            d = float(v.max())
            for a, b, va, vb in zip(idx[:-1], idx[1:], v[:-1], v[1:], strict=True):
                na, nb = pos[a], pos[b]
                if nb - na <= 1:
                    continue
                if edge_differs(va, vb, floor, d):
                    k = order[(na + nb) // 2]
                    if k in self._decided:
                        continue
                    pa, pb = self.points[a].phi_i_deg, self.points[b].phi_i_deg
                    reason = f"edge bisect h={m * self.step / 2:g} between phi_i {pa:g} and {pb:g}"
                    rows.append(self._row(batch, k, reason, pl.theta))
        return rows

    # ---- 4. the estimate
    def grid(self, theta: float) -> np.ndarray:
        """The plane's V on the (G, G) grid [phi_i, phi_r], NaN where not measured."""
        from estimation.grid import check_step

        g = check_step(self.step)
        V = np.full((g, g), np.nan)
        for (i, j), k in self._planes[theta].cells.items():
            v = self.values.get(k)
            if v is not None and math.isfinite(v):
                V[i, j] = v
        return V

    def bin_cells(self, theta: float) -> dict[int, np.ndarray]:
        """The plane's reachable pairs by half-vector bin m (h = m·step/2): each an (n, 2) array
        of grid indices [i(phi_i), j(phi_r)], phi_i ascending."""
        return {
            m: np.array([self._cell(k) for k in idx], dtype=int)
            for m, idx in self._planes[theta].bins.items()
        }

    def estimate(self, theta: float, budget_s: float | None = None):
        """The estimator on the plane's V (deterministic: counted work, a loose clock guard);
        ``budget_s``: its work budget (s; default the planner's per-estimate budget)."""
        from estimation.estimator import EstimateOptions, estimate_profile

        b = self.estimate_budget_s if budget_s is None else float(budget_s)
        opts = EstimateOptions(time_budget_s=b, guard_s=max(60.0, 8 * b), uncertainty=False)
        key = (theta, b, self._observed)
        if self._last_estimate is not None and self._last_estimate[0] == key:
            return self._last_estimate[1]
        est = estimate_profile(self.grid(theta), self.step, opts)
        self._last_estimate = (key, est)
        return est

    def _estimate_step(self, pl: _Plane, batch: int) -> tuple[list[Decision], str]:
        """Rule 4 and 5: the plane's estimate, then its points or why the plane is done. Before
        a plane is declared done, the final estimator (``final_budget_s`` of counted work, the
        one ``estimate SESSION.h5`` uses) has the last word: when its join differs from the
        planner's by more than the target, the plane goes on with it (and from then on every
        estimate of the plane uses that budget: the rows say "final estimate")."""
        from estimation.errors import InputError

        final = pl.theta in self._final_mode
        try:
            est = self.estimate(pl.theta, self.final_budget_s if final else None)
        except InputError as exc:
            return [], f"plane {pl.theta:g} done: {exc}"
        rows, done = self._decide(pl, batch, est, final)
        if rows or final or self.final_budget_s <= self.estimate_budget_s:
            return rows, done
        if est.profile is None or len(est.faces) > ROUGH_FACES:
            return rows, done
        try:
            fin = self.estimate(pl.theta, self.final_budget_s)
        except InputError:
            return rows, done
        if fin.profile is not None and _vertex_difference(fin.profile, est.profile) <= (
            self.settings.target
        ):
            return rows, done + f" (the final estimate agrees, {self.final_budget_s:g} s)"
        rows2, done2 = self._decide(pl, batch, fin, True)
        if rows2:
            self._final_mode.add(pl.theta)
            return rows2, ""
        return [], done2 + f" (the final estimate, {self.final_budget_s:g} s)"

    def _decide(self, pl: _Plane, batch: int, est, final: bool) -> tuple[list[Decision], str]:
        """The rows an estimate calls for, or ([], why the plane is done)."""
        from estimation.forward import visible_measure

        st = self.status[pl.theta]
        st.estimate = est
        self._new_estimates.append((pl.theta, est))
        if est.profile is None:
            return [], f"plane {pl.theta:g} done: no profile found"
        if len(est.faces) > ROUGH_FACES:
            return [], (
                f"plane {pl.theta:g} done: rough ({len(est.faces)} faces): d(h) and V measured "
                "to the noise along every face's sweep"
            )
        tag = " [final estimate]" if final else ""
        prof = est.profile
        V = self.grid(pl.theta)
        floor, rel = est.noise
        top = float(np.nanmax(V))
        floor = max(floor, self.noise_floor, 1e-6 * top)
        rel = rel if rel > 0 else 0.0
        Vb = visible_measure(prof, self.step)
        sigma = floor + rel * np.abs(Vb)
        cand = self._candidates(pl)
        target = self.settings.target
        # joins that differ from the best by no more than the target are the same answer
        alts = [
            a
            for a in est.alternatives
            if not _same(a, prof) and _vertex_difference(a, prof) > target
        ]
        st.reproducing = 1 + len(alts)
        st.undecided = st.unconfirmed = False
        cov, A = _vertex_covariance(prof, V, sigma, self.step)
        stds = _vertex_stds(cov, A) / prof.width
        st.vertex_std = stds
        st.uncertainty = float(stds.max()) if stds.size else math.nan
        # a misfit that counts: beyond EDGE_SIGMA of the noise and of REL_GUESS of V (with
        # near-exact data the estimator's own tolerance flips with the last digits of V)
        misfit = int(est.joins_reproducing) == 0 and self._misfit_bins(pl, est, sigma)
        if misfit:
            rows = self._misfit(pl, batch, est, V, sigma, tag)
            if rows:
                return rows, ""
        q = self._other_order(pl, prof, Vb, (floor + rel * top) / top)
        if q is not None and _vertex_difference(q, prof) > target:
            if not any(_same(q, a) for a in alts):
                alts.append(q)
        alts, rows, notes = self._weigh_alternatives(pl, batch, prof, alts, V, Vb, sigma, cand, tag)
        if rows:
            return rows, ""
        rows = self._model_edges(pl, batch, Vb, sigma, cand, tag)
        if rows:
            return rows, ""
        amb = self._ambiguity(pl, prof, Vb, sigma)
        if amb:
            # a facet seen whole from no reachable pair: the truth's, or one the estimator
            # put where the data are thin; the swept bins measured whole first, then the verdict
            rows = self._fill(pl, batch, est, V, sigma, "unseen facet in the estimate", tag)
            if rows:
                return rows, ""
            st.undecided = True
            return [], f"plane {pl.theta:g} done: undecided: {amb}"
        if alts:
            where = self._unreachable_disagreement(pl, prof, alts, sigma)
            st.undecided = True
            worst = max(_vertex_difference(a, prof) for a in alts)
            differ = (
                f"{1 + len(alts)} joins reproduce V (vertices up to "
                f"{100 * min(worst, 9.99):.2f} % of the width apart; every reachable pair "
                f"together tells them apart by {notes} sigma at most)"
            )
            if where:
                return [], (
                    f"plane {pl.theta:g} done: undecided: {differ}; they differ at pairs "
                    f"the arms cannot reach: {where}"
                )
            return [], (
                f"plane {pl.theta:g} done: undecided: {differ} and no pair of the grid tells "
                "them apart"
            )
        if misfit:
            st.unconfirmed = True
            return [], (
                f"plane {pl.theta:g} done: unconfirmed: no join of the faces reproduces the "
                "measured V (misfits above 3 sigma and 1 % of V), with every misfit bin measured "
                f"whole; the estimate is the closest (worst vertex uncertainty "
                f"{100 * st.uncertainty:.2f} % of the width)"
            )
        if st.uncertainty <= target:
            return [], (
                f"plane {pl.theta:g} done: target reached: one join, worst vertex uncertainty "
                f"{100 * st.uncertainty:.2f} % of the width <= {100 * target:g} %"
            )
        rows = self._uncertainty_points(pl, batch, prof, cov, A, Vb, sigma, cand, stds, tag)
        if rows:
            return rows, ""
        return [], (
            f"plane {pl.theta:g} done: no reachable point reduces the uncertainty further "
            f"(worst vertex {100 * st.uncertainty:.2f} % of the width)"
        )

    def _misfit(self, pl: _Plane, batch: int, est, V, sigma, tag: str) -> list[Decision]:
        """No join reproduces V (the estimator's ``joins_reproducing`` is 0): the half-vector
        bins where the model misses the measured points by more than EDGE_SIGMA sigma are
        measured whole (the two worst first), so that the estimator gets the shadow edges'
        every incidence, as the raster gives them."""
        return self._fill(pl, batch, est, V, self._misfit_sigma(est, sigma), "no join reproduces V",
                          tag, EDGE_SIGMA)  # fmt: skip

    def _misfit_sigma(self, est, sigma: np.ndarray) -> np.ndarray:
        """The misfit scale: one sample's noise, and at least REL_GUESS of the model's V."""
        Vm = est.V_model
        if Vm is None:
            return sigma
        return np.maximum(sigma, REL_GUESS * np.abs(Vm))

    def _misfit_bins(self, pl: _Plane, est, sigma: np.ndarray) -> bool:
        """Does the model miss a measured point of a swept bin by more than EDGE_SIGMA of
        :meth:`_misfit_sigma`?"""
        Vm = est.V_model
        if Vm is None:
            return False
        sg = self._misfit_sigma(est, sigma)
        for m in sorted(mm for t, mm in self._swept if t == pl.theta):
            idx, v = self._bin_values(pl, m)
            if not idx:
                continue
            ij = np.array([self._cell(k) for k in idx])
            r = np.abs(v - Vm[ij[:, 0], ij[:, 1]]) / sg[ij[:, 0], ij[:, 1]]
            if float(r.max()) > EDGE_SIGMA:
                return True
        return False

    def _fill(
        self, pl: _Plane, batch: int, est, V, sigma, why: str, tag: str, above: float = -1.0
    ) -> list[Decision]:
        """The swept bins whose model misses a measured point by more than ``above`` sigma,
        and that have points left, measured whole: the two worst first. Not beyond
        FILL_MAX_FRACTION of the plane's reachable points (the plan's point economy)."""
        Vm = est.V_model if est.V_model is not None else None
        if Vm is None:
            return []
        room = int(FILL_MAX_FRACTION * len(pl.cells)) - sum(
            1 for k in self._decided if self.points[k].theta_deg == pl.theta
        )
        worst: dict[int, float] = {}
        for m in sorted(mm for t, mm in self._swept if t == pl.theta):
            idx, v = self._bin_values(pl, m)
            if not idx or all(k in self._decided for k in pl.bins[m]):
                continue
            ij = np.array([self._cell(k) for k in idx])
            r = float((np.abs(v - Vm[ij[:, 0], ij[:, 1]]) / sigma[ij[:, 0], ij[:, 1]]).max())
            if r > above:
                worst[m] = r
        rows: list[Decision] = []
        for m in sorted(worst, key=lambda mm: (-worst[mm], mm))[:2]:
            todo = [k for k in pl.bins[m] if k not in self._decided]
            if len(rows) + len(todo) > room:
                break
            # (no number in the reason: it is compared on resume, the residual is not stable)
            reason = f"fill h={m * self.step / 2:g}: {why}: the bin measured whole{tag}"
            rows += [self._row(batch, k, reason, pl.theta) for k in todo]
        return rows

    def _model_edges(self, pl: _Plane, batch: int, Vb, sigma, cand, tag: str) -> list[Decision]:
        """The estimate checked where it is most easily wrong: along each half-vector bin the
        model V's kinks (its shadow edges: a second difference above EDGE_SIGMA sigma) whose
        two neighbours are not both measured get them measured, so that a join that reproduces
        V only on the points measured so far meets the points that would rule it out."""
        idx_left = set(int(k) for k in cand[0])
        rows: list[Decision] = []
        seen: set[int] = set()
        for m in sorted(pl.bins):
            order = pl.bins[m]
            if len(order) < 3:
                continue
            ij = [self._cell(k) for k in order]
            mv = np.array([Vb[i, j] for i, j in ij])
            sg = np.array([sigma[i, j] for i, j in ij])
            if float(mv.max()) <= HOT_SIGMA * float(sg.min()):
                continue
            for n in model_kinks(mv, sg):
                todo = [order[q] for q in (n - 1, n, n + 1) if order[q] in idx_left]
                todo = [k for k in todo if k not in seen]
                if not todo:
                    continue
                phi = self.points[order[n]].phi_i_deg
                reason = (
                    f"model edge h={m * self.step / 2:g} at phi_i {phi:g}: the estimate's "
                    f"shadow edge, not yet bracketed{tag}"
                )
                for k in todo:
                    seen.add(k)
                    rows.append(self._row(batch, k, reason, pl.theta))
            if len(rows) >= 4 * self.settings.batch_points:
                break
        return rows

    def _reach(self, pl: _Plane) -> np.ndarray:
        """The plane's reachable pairs as a symmetric (G, G) bool grid [phi_i, phi_r]."""
        from estimation.grid import check_step

        g = check_step(self.step)
        reach = np.zeros((g, g), bool)
        for i, j in pl.cells:
            reach[i, j] = reach[j, i] = True
        return reach

    def _ambiguity(self, pl: _Plane, prof, Vb: np.ndarray, sigma: np.ndarray) -> str:
        """Would the reachable pairs measure the estimate's every facet, were it the truth?
        The experiment oracle's first condition (estimation.experiment.fully_visible) applied
        to the estimate itself: a facet that no reachable pair sees whole has a length the
        data do not measure. '' when every facet is seen whole; else which and what would."""
        from estimation.experiment import fully_visible

        reach = self._reach(pl)
        vis = fully_visible(prof, self.step, reach)
        if vis.all():
            return ""
        k = int(np.argmin(vis))
        if fully_visible(prof, self.step)[k]:
            where = "; pairs of its bin outside the arms' reach would see it whole"
        else:
            where = "; no pair of the grid sees it whole (always partly shadowed)"
        return (
            f"facet {k} (normal {float(prof.alpha_deg[k]):.1f} deg) is never lit and seen whole "
            f"from a reachable pair, so its length is not measured{where}"
        )

    def _other_order(self, pl: _Plane, prof, Vb: np.ndarray, tol: float):
        """The oracle's second condition applied to the estimate: another order of the
        estimated facets whose V is within ``tol`` × max V of the estimate's at every reachable
        pair (estimation.experiment.other_order; ``tol`` ~ two samples' noise), or None. It
        joins the alternatives, weighed like them (:meth:`_weigh_alternatives`)."""
        from estimation.experiment import other_order

        try:
            return other_order(prof, Vb, self.step, 2.0 * tol, 5_000_000, self._reach(pl))
        except (RuntimeError, ValueError):
            return None

    def _cell(self, index: int) -> tuple[int, int]:
        p = self.points[index]
        return self._ij(p.phi_i_deg), self._ij(p.phi_r_deg)

    def _candidates(self, pl: _Plane) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Reachable points of the plane not decided yet: (plan indices, i, j)."""
        items = [(k, i, j) for (i, j), k in pl.cells.items() if k not in self._decided]
        if not items:
            return np.zeros(0, int), np.zeros(0, int), np.zeros(0, int)
        arr = np.array(items, dtype=int)
        return arr[:, 0], arr[:, 1], arr[:, 2]

    def _weigh_alternatives(self, pl, batch, prof, alts, V, Vb, sigma, cand, tag: str = ""):
        """The joins that reproduce V besides the best, weighed by what the reachable pairs can
        tell: per alternative, the chi-square of its V against the best's, in units of one
        sample's noise, over every reachable pair (P) and over the measured ones (M).
        P < CHI2_DECIDE: no measurement on the arms decides it (it stays: undecided);
        M < CHI2_DECIDE <= P: the unmeasured pairs where they differ most are measured until
        they would add up ("disagreement of joins"); else the measured points decide — the
        alternative is dropped when it fits them worse than the best by CHI2_DECIDE / 2.
        Returns (the alternatives left, the rows, sqrt of the largest P left as text)."""
        from estimation.forward import visible_measure

        if not alts:
            return [], [], ""
        ci = np.array([i for i, _ in pl.cells], int)
        cj = np.array([j for _, j in pl.cells], int)
        meas = np.isfinite(V[ci, cj])
        idx, ii, jj = cand
        n = len(alts) + 1
        left, rows, seen, pmax = [], [], set(), 0.0
        for a in alts:
            Va = visible_measure(a, self.step)
            D2 = join_chi2(Va, Vb, sigma)
            P = float(D2[ci, cj].sum())
            M = float(D2[ci, cj][meas].sum())
            if P < CHI2_DECIDE:
                left.append(a)
                pmax = max(pmax, P)
                continue
            if M < CHI2_DECIDE and idx.size:
                d2 = D2[ii, jj]
                order = np.argsort(-d2, kind="stable")
                acc = M
                for t in order[: 2 * self.settings.batch_points]:
                    if acc >= 2 * CHI2_DECIDE or d2[t] <= 0.0:
                        break
                    acc += float(d2[t])
                    k = int(idx[t])
                    if k in seen:
                        continue
                    seen.add(k)
                    reason = (
                        f"disagreement of joins ({n} reproduce V; {math.sqrt(d2[t]):.1f} sigma "
                        f"here, {math.sqrt(M):.1f} measured so far){tag}"
                    )
                    rows.append(self._row(batch, k, reason, pl.theta))
                continue
            r_alt = ((V[ci, cj][meas] - Va[ci, cj][meas]) / sigma[ci, cj][meas]) ** 2
            r_best = ((V[ci, cj][meas] - Vb[ci, cj][meas]) / sigma[ci, cj][meas]) ** 2
            if float(r_alt.sum() - r_best.sum()) < CHI2_DECIDE / 2:
                left.append(a)  # the measured points do not rule it out
                pmax = max(pmax, P)
        return left, rows, f"{math.sqrt(pmax):.1f}"

    def _disagreement(self, pl, batch, prof, alts, sigma, cand, tag: str = "") -> list[Decision]:
        from estimation.forward import visible_measure

        idx, ii, jj = cand
        if idx.size == 0:
            return []
        Vb = visible_measure(prof, self.step)
        D = np.zeros(idx.size)
        for a in alts:
            Va = visible_measure(a, self.step)
            D = np.maximum(D, np.abs(Va[ii, jj] - Vb[ii, jj]) / sigma[ii, jj])
        order = np.argsort(-D, kind="stable")
        n = len(alts) + 1
        rows = []
        for t in order[: 2 * self.settings.batch_points]:
            if D[t] <= DISAGREE_SIGMA:
                break
            rows.append(
                self._row(batch, int(idx[t]), f"disagreement of joins ({n} reproduce V; "
                          f"{D[t]:.1f} sigma){tag}", pl.theta)
            )  # fmt: skip
        return rows

    def _unreachable_disagreement(self, pl, prof, alts, sigma) -> str:
        """Where on the grid outside the reachable pairs the joins differ (the pairs that would
        decide), as text; '' when nowhere."""
        from estimation.forward import visible_measure

        Vb = visible_measure(prof, self.step)
        D = np.zeros_like(Vb)
        for a in alts:
            D = np.maximum(D, np.abs(visible_measure(a, self.step) - Vb) / sigma)
        D[self._reach(pl)] = 0.0
        bad = np.argwhere(D > DISAGREE_SIGMA)
        if bad.size == 0:
            return ""
        bad = bad[bad[:, 0] <= bad[:, 1]] if (bad[:, 0] <= bad[:, 1]).any() else bad
        top = bad[np.argsort(-D[bad[:, 0], bad[:, 1]], kind="stable")[:4]]
        s = self.step
        pairs = ", ".join(f"({(i + 1) * s:g}, {(j + 1) * s:g})" for i, j in top)
        sep = np.abs(bad[:, 0] - bad[:, 1]) * s
        why = []
        if (sep < self.limits.min_separation_deg).any():
            why.append(f"arm separation < {self.limits.min_separation_deg:g} deg")
        if (sep >= self.limits.min_separation_deg).any():
            why.append("outside the arm limits")
        return f"(phi_i, phi_r) = {pairs} ({len(bad)} pairs; {', '.join(why)})"

    def _uncertainty_points(
        self, pl, batch, prof, cov, A, Vb, sigma, cand, stds, tag: str = ""
    ) -> list[Decision]:
        """Greedy: the point that shrinks the worst vertex's variance most per second of
        motion from where the arms are (then from that point), the covariance updated after
        each pick (rank one)."""
        idx, ii, jj = cand
        if idx.size == 0 or cov is None:
            return []
        J = _jacobian(prof, self.step)[:, ii, jj].T  # (n, P)
        xyz = coords([self.points[int(k)] for k in idx])
        per = self.motion.per_point_s

        def seconds_to(c: int | None) -> np.ndarray:
            here = self.last_position if c is None else self.points[int(idx[c])]
            if here is None:
                return np.full(idx.size, per)
            a = np.array([[here.theta_deg, here.phi_i_deg, here.phi_r_deg]])
            return per + move_costs(np.repeat(a, len(xyz), 0), xyz, self.motion)

        picks = greedy_uncertainty_points(
            J, sigma[ii, jj] ** 2, cov, A, prof.width, self.settings.target,
            self.settings.batch_points, seconds_to,
        )  # fmt: skip
        w = prof.width
        rows = []
        for c, k, vk in picks:
            reason = f"vertex uncertainty: vertex {k} at {100 * vk / w:.2f} % of the width{tag}"
            rows.append(self._row(batch, int(idx[c]), reason, pl.theta))
        return rows

    # ------------------------------------------------------------------ the report
    def projected_points(self) -> int:
        """Points still to measure until the stop, projected (for the ETA): the pending ones,
        a batch per halving of the worst uncertainty above the target, and for each plane not
        started as many as the planes before took."""
        if self.stopped:
            return len(self.pending())
        n = len(self.pending())
        target = self.settings.target
        per_plane = []
        for t in self.thetas:
            st = self.status[t]
            used = sum(1 for d in self.decisions if d.is_point and d.theta == t)
            if t in self._done:
                per_plane.append(used)
            elif math.isfinite(st.uncertainty) and st.uncertainty > target:
                n += self.settings.batch_points * math.ceil(math.log2(st.uncertainty / target))
        avg = int(np.mean(per_plane)) if per_plane else 0
        for t in self.thetas:
            if t not in self._done and t not in self._surveyed:
                n += avg or len(self._planes[t].bins) * 2
        if self.settings.max_points is not None:
            n = min(n, max(self.settings.max_points - len(self._decided), 0) + len(self.pending()))
        return n

    def summary(self) -> dict:
        """A JSON-ready summary: points decided and measured, why it stopped, per plane."""
        return {
            "points_decided": len(self._decided),
            "points_measured": len(self.values),
            "candidates_reachable": self.reachable_count,
            "stop_reason": self.stop_reason,
            "planes": {
                f"{t:g}": {
                    "state": st.state,
                    "uncertainty": st.uncertainty,
                    "joins_reproducing": st.reproducing,
                    "undecided": st.undecided,
                    "unconfirmed": st.unconfirmed,
                    "done": st.done_reason,
                }
                for t, st in self.status.items()
            },
        }


def run_virtual(
    planner: AdaptivePlanner,
    measure: Callable[[PlanPoint], float],
    order: Callable[[list[PlanPoint]], list[PlanPoint]] | None = None,
    clock: Callable[[], float] | None = None,
) -> list[PlanPoint]:
    """Drive ``planner`` with ``measure(point) -> V`` until it stops (benchmarks, the dry run of
    an adaptive plan on a virtual sample); returns the points in measuring order. ``order``
    orders each batch (default: as chosen); ``clock`` gives the elapsed instrument time (s)."""
    route: list[PlanPoint] = []
    while True:
        todo = planner.pending()
        if not todo:
            planner.next_batch(clock() if clock is not None else 0.0)
            if planner.stopped and not planner.pending():
                return route
            todo = planner.pending()
        if order is not None:
            todo = order(todo)
        for p in todo:
            planner.observe(p.index, measure(p))
            route.append(p)


# ---------------------------------------------------------------------- the plan the engine runs
def adaptive_run(planner: AdaptivePlanner, settings: RunSettings) -> PlanGenerator:
    """The adaptive plan as the run engine runs it (:mod:`app.plans.messages`): the start
    document, the lamp on and ready, then batches from ``planner`` until it stops — each
    announced (a decision document the session stores first), ordered for motion from where
    the arms are, measured, every measured V given to the planner (what ``Measure`` returns),
    the planner's estimates published — then the lamp off and the arms parked. The time budget
    reads the instrument time: the motion model of the points measured, or the wall clock when
    the instrument runs on it and that is longer. Returns the points measured."""
    from app.documents import STATUS_OK
    from app.plans.ordering import order_points
    from app.plans.raster import arm_limits, lamp_ready

    s, pl, plan = settings, planner, planner.plan
    axes = yield Axes()
    limits = arm_limits(s.limits, tuple(axes))
    resumed = bool(s.skip) or bool(pl.values)
    yield Open(plan.name, plan.to_toml(), len(plan), pl.projected_points(), resumed)
    yield Checkpoint()
    lamp = yield from lamp_ready(s)
    done_before = len(pl.values)
    yield Log(
        f"lamp ready, output {lamp.output:.3f}; adaptive plan '{plan.name}': "
        f"{pl.reachable_count} reachable candidates"
        + (f", {done_before} already measured" if done_before else "")
    )
    model_done_s = 0.0  # model seconds of the points measured
    measured = 0
    while True:
        yield Checkpoint()
        todo = pl.pending()
        if not todo:
            wall = yield Elapsed()
            rows = pl.next_batch(max(model_done_s, wall if s.sleep is None else 0.0))
            for theta, est in pl.take_estimates():
                if est is None or getattr(est, "profile", None) is None:
                    continue
                prof = est.profile.normalised()
                yield Estimate(len(pl.values), theta, prof.x, prof.z, est.residual_rms)
            if rows:
                yield from _announce(pl, rows, s)
            todo = pl.pending()
            if not todo:
                if pl.stopped:
                    break
                raise RuntimeError("the adaptive planner chose no point and did not stop")
        start = yield Positions()
        route = list(order_points(todo, s.motion, limits, start=start).points)
        yield Route(route, projected=pl.projected_points)
        per = model_remaining(route, s.motion, s.settle_s)
        for k, p in enumerate(route):
            yield Checkpoint()
            doc = yield Measure(p)
            pl.observe(doc.plan_index, doc.visible if doc.status == STATUS_OK else math.nan)
            measured += 1
            model_done_s += float(per[k] - per[k + 1])
    yield Close()
    return measured


def _announce(pl: AdaptivePlanner, rows: list[Decision], s: RunSettings) -> PlanGenerator:
    """A batch's decision document and its log line."""
    worst = [st.uncertainty for st in pl.status.values() if math.isfinite(st.uncertainty)]
    per = s.motion.per_point_s + 0.3
    yield Decide(
        int(rows[0].batch),
        tuple(rows),
        max(worst) if worst else math.nan,
        pl.projected_points() * per,
        pl.stop_reason,
    )
    n = sum(1 for r in rows if r.is_point)
    kinds: dict[str, int] = {}
    for r in rows:
        if r.is_point:
            key = r.reason.split(":")[0].split(" h=")[0].split(" (")[0]
            kinds[key] = kinds.get(key, 0) + 1
    what = ", ".join(f"{v} {k}" for k, v in kinds.items())
    if n:
        yield Log(f"adaptive batch {rows[0].batch}: {n} points ({what})")
