"""Work budgets: the estimator stops on work counted, not on the clock.

The same input must give the same output on any machine and under any load (CONVENTIONS.md §5),
so every "enough" inside the estimator (the join search, the refinement, annealing, the rough
regime's iterations) counts *work*: forward-model evaluations weighted by their size, and search
nodes. A time budget in seconds is turned into work units once, with a fixed rate measured on the
project's reference machine (docs/benchmarks.md), never with a clock reading.

The wall clock is kept only as an outer guard: when it fires (a machine many times slower than
the reference, or heavily loaded) the estimate stops early and its report says so, because that
output may then differ from run to run. Its default, :data:`GUARD_FACTOR` times the time budget,
is far above what the counted work takes on a slow and loaded machine (the worst measured,
docs/benchmarks.md: 1.8× the budget with two CPU hogs), so that it fires in no normal use.

Units: one unit is about one microsecond of the reference machine's work. A forward model of N
facets on a grid of G directions costs ``forward_cost(N, G)`` = 20 + N·G/180 units (measured:
20 µs fixed, 1.8e8 facet-directions per second; ``benchmarks/budget.py``).
"""

from __future__ import annotations

import contextlib
import contextvars
import time
from dataclasses import dataclass, field

#: Units of work per second of the reference machine.
UNITS_PER_SECOND = 1.0e6
#: The share of a time budget given to counted work: the rest covers what is not counted
#: (Python overhead, least-squares linear algebra), so that the reference machine finishes well
#: inside the budget and the wall-clock guard does not fire.
WORK_SHARE = 0.6
#: The default wall-clock guard, in time budgets: ≥ 5× the worst wall time of the counted work
#: measured (a 20 s budget took up to 36 s under two CPU hogs on the 2-core reference machine,
#: including the first run's compilation of the kernels)
GUARD_FACTOR = 10.0
#: Fixed cost of one forward-model call, and facet-directions per unit.
_CALL_UNITS = 20.0
_FACET_DIRECTIONS_PER_UNIT = 180.0
#: Units of one node of the join search (estimation._join_kernel; benchmarks/budget.py).
NODE_UNITS = 6.0
#: One least-squares evaluation of estimation.refine besides its forward model: a fixed part
#: (scipy's bookkeeping), and per residual row and free parameter (the trust region's linear
#: algebra, amortised over the Jacobian's columns); and a fit's setup, per grid cell.
EVAL_UNITS = 60.0
ROW_UNITS = 0.0006
FIT_CELL_UNITS = 0.05
#: The rough regime's work besides the forward model, per grid cell of one evaluation (the
#: masked quantity, the scale and floor fit, the misfit: ~0.02 µs a cell measured on a 255²
#: and 359² grid of ~1900 facets, benchmarks/measured.py)
MISFIT_CELL_UNITS = 0.02
#: The instrument's angular response (estimation.response.apply_response), per grid cell and
#: kernel tap: ~0.003–0.005 µs measured on a 361² grid with 11 taps
RESPONSE_TAP_UNITS = 0.004


def forward_cost(n_facets: int, n_directions: int, evaluations: int = 1) -> float:
    """Work units of ``evaluations`` forward models of ``n_facets`` facets on ``n_directions``
    grid directions (G = 180/s − 1)."""
    return evaluations * (_CALL_UNITS + n_facets * n_directions / _FACET_DIRECTIONS_PER_UNIT)


@dataclass
class WorkBudget:
    """A budget of work units for one estimate, with a wall-clock outer guard.

    ``seconds``: the user's time budget (``--time-budget``); the work limit is
    ``seconds × UNITS_PER_SECOND × WORK_SHARE``. ``guard_s``: seconds after creation at which the
    wall-clock guard fires (default: :data:`GUARD_FACTOR` × ``seconds``).
    """

    seconds: float
    guard_s: float | None = None
    used: float = 0.0
    guard_fired: bool = False
    #: units used per stage of the estimate (:meth:`split`), for the report
    stages: dict = field(default_factory=dict)
    _t0: float = field(default_factory=time.perf_counter, repr=False)
    _split_at: float = field(default=0.0, repr=False)

    @property
    def limit(self) -> float:
        return self.seconds * UNITS_PER_SECOND * WORK_SHARE

    @property
    def guard_at(self) -> float:
        """perf_counter() value at which the wall-clock guard fires."""
        return self._t0 + self.guard_seconds

    @property
    def guard_seconds(self) -> float:
        """Seconds from creation after which the wall-clock guard fires."""
        return GUARD_FACTOR * self.seconds if self.guard_s is None else float(self.guard_s)

    def charge(self, units: float) -> None:
        self.used += float(units)

    def left(self, fraction: float = 1.0) -> float:
        """Units left before ``fraction`` of the limit is used (negative when past it)."""
        return fraction * self.limit - self.used

    def guard(self) -> bool:
        """Has the wall-clock guard fired? (Remembered: the report names it.)"""
        if not self.guard_fired and time.perf_counter() > self.guard_at:
            self.guard_fired = True
        return self.guard_fired

    def exhausted(self, fraction: float = 1.0) -> bool:
        """Is ``fraction`` of the work limit used, or has the wall-clock guard fired?"""
        return self.used >= fraction * self.limit or self.guard()

    def mark(self, fraction: float) -> float:
        """The work level (units) ``fraction`` of the limit from now: a stop relative to the
        work already done, for :meth:`past`."""
        return self.used + fraction * self.limit

    def past(self, level: float) -> bool:
        """Is the work used at or past ``level`` (units, e.g. from :meth:`mark`), or has the
        wall-clock guard fired?"""
        return self.used >= level or self.guard()

    def split(self, stage: str) -> None:
        """Record the units used since the last split as ``stage``'s (added up if repeated)."""
        self.stages[stage] = self.stages.get(stage, 0.0) + self.used - self._split_at
        self._split_at = self.used

    def report(self) -> dict:
        """What the work decided (the same on every machine); the wall time is in
        :meth:`timings`."""
        return {
            "work_units": self.used,
            "work_limit": self.limit,
            "work_units_by_stage": dict(self.stages),
            "time_budget_s": self.seconds,
            "wall_clock_guard_fired": self.guard_fired,
        }

    def wall_s(self) -> float:
        """Wall seconds since creation (a timing: machine and load dependent)."""
        return time.perf_counter() - self._t0


def timings_report(stages_s: dict, wall_s: float) -> dict:
    """A report's ``timings`` section: wall seconds (in all and by stage), the machine and its
    threads. The only part of a report that differs between machines, thread counts and load:
    any comparison of two reports leaves it out (docs/estimator.md §10)."""
    import os
    import platform

    try:
        from numba import get_num_threads

        numba_threads = int(get_num_threads())
    except Exception:  # noqa: BLE001 - a report never fails on its timings
        numba_threads = None
    try:
        from threadpoolctl import threadpool_info

        blas = [
            {k: i.get(k) for k in ("internal_api", "architecture", "num_threads")}
            for i in threadpool_info()
            if i.get("user_api") == "blas"
        ]
    except Exception:  # noqa: BLE001
        blas = []
    return {
        "wall_s": float(wall_s),
        "stages_s": {k: float(v) for k, v in stages_s.items()},
        "machine": {
            "processor": platform.processor() or platform.machine(),
            "cpus": os.cpu_count(),
            "numba_threads": numba_threads,
            "blas": blas,
        },
    }


_ACTIVE: contextvars.ContextVar[WorkBudget | None] = contextvars.ContextVar(
    "microbrdf_work_budget", default=None
)


@contextlib.contextmanager
def active(budget: WorkBudget):
    """Make ``budget`` the one that :func:`charge` charges, in this thread, for the block."""
    token = _ACTIVE.set(budget)
    try:
        yield budget
    finally:
        _ACTIVE.reset(token)


def current() -> WorkBudget | None:
    """The budget active in this thread, if any."""
    return _ACTIVE.get()


def charge(units: float) -> None:
    """Charge the active budget (no-op when none is active)."""
    b = _ACTIVE.get()
    if b is not None:
        b.used += float(units)


def charge_forward(n_facets: int, n_directions: int, evaluations: int = 1) -> None:
    """Charge ``evaluations`` forward models to the active budget."""
    b = _ACTIVE.get()
    if b is not None:
        b.used += forward_cost(n_facets, n_directions, evaluations)
