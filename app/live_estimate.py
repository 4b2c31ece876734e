"""The live estimate: a document-stream consumer that re-estimates the cross-section as points come.

Subscribe an :class:`LiveEstimator` to a run engine (or a replay, :mod:`app.replay`). It keeps,
per plane theta, the grid of V (CONVENTIONS.md §3, NaN where not measured) filled from the point
documents' ``visible``. Every ``every`` points it hands a copy of the grids to ONE worker thread,
which runs the estimator per plane (:class:`estimation.incremental.IncrementalEstimator`: the
last join is kept while the main faces stay the same) (the paper plan measures only
phi_i < phi_r; the estimator handles one-sided data and averages reciprocal pairs when both are
there) and publishes the result with ``publish(point_count, theta_deg, x, z, residual_rms)`` —
the engine's :meth:`app.engine.RunEngine.publish_estimate`, which puts an estimate document into
the same stream (the session writer stores it).

The consumer never blocks the engine: a point costs one array store; a snapshot is a copy of the
grids; if the worker is still busy the newest snapshot replaces any waiting one (estimates are
skipped, never queued up). Nothing is published after the stop document.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np

from app.documents import Document, PointDoc, StartDoc, StopDoc
from app.plans.loader import parse_plan
from estimation.errors import InputError
from estimation.estimator import EstimateOptions
from estimation.grid import check_step
from estimation.incremental import IncrementalEstimator

log = logging.getLogger(__name__)

Publish = Callable[[int, float, list[float], list[float], float], None]


@dataclass
class LiveResult:
    """One finished live estimate (also kept in :attr:`LiveEstimator.results`)."""

    point_count: int
    theta_deg: float
    x: np.ndarray
    z: np.ndarray
    residual_rms: float
    seconds: float


class LiveEstimator:
    """See the module docstring. ``step_deg`` None: taken from the start document's plan.
    ``min_points``: V samples a plane needs before it is estimated."""

    def __init__(
        self,
        publish: Publish | None,
        every: int = 500,
        step_deg: float | None = None,
        options: EstimateOptions | None = None,
        min_points: int = 20,
    ) -> None:
        if every < 1:
            raise ValueError("every must be >= 1")
        self.publish = publish
        self.every = int(every)
        self.step_deg = step_deg
        self.options = options or EstimateOptions(time_budget_s=5.0)
        self.min_points = int(min_points)
        self.results: list[LiveResult] = []
        self.errors: list[str] = []
        self._grids: dict[float, np.ndarray] = {}
        self._count = 0  # point documents seen
        self._lock = threading.Lock()
        self._cv = threading.Condition(self._lock)
        self._pending: tuple[int, dict[float, np.ndarray]] | None = None
        self._busy = False
        self._stopped = False
        self._thread: threading.Thread | None = None
        self._incremental: dict[float, IncrementalEstimator] = {}  # per plane: keeps the join

    # ------------------------------------------------------------------ the stream
    def __call__(self, doc: Document) -> None:
        if isinstance(doc, StartDoc):
            self._on_start(doc)
        elif isinstance(doc, PointDoc):
            self._on_point(doc)
        elif isinstance(doc, StopDoc):
            with self._lock:
                self._stopped = True
                self._pending = None
                self._cv.notify_all()

    def _on_start(self, doc: StartDoc) -> None:
        if self.step_deg is None:
            try:
                step = parse_plan(doc.plan_toml, "plan").step_deg
            except InputError:
                step = math.nan
            self.step_deg = step if math.isfinite(step) else None
        with self._lock:
            self._stopped = False
        if self.step_deg is not None:
            try:
                check_step(self.step_deg)
            except InputError:
                log.warning("live estimate off: step %s does not divide 180", self.step_deg)
                self.step_deg = None
        if self._thread is None and self.step_deg is not None:
            self._thread = threading.Thread(target=self._work, name="live-estimate", daemon=True)
            self._thread.start()

    def _grid(self, theta: float) -> np.ndarray:
        g = self._grids.get(theta)
        if g is None:
            n = check_step(self.step_deg)  # type: ignore[arg-type]
            g = np.full((n, n), np.nan)
            self._grids[theta] = g
        return g

    def _on_point(self, doc: PointDoc) -> None:
        self._count += 1
        s = self.step_deg
        if s is not None and math.isfinite(doc.visible):
            i = round(doc.phi_i_deg / s) - 1
            j = round(doc.phi_r_deg / s) - 1
            g = self._grid(round(float(doc.theta_deg), 6))
            if 0 <= i < g.shape[0] and 0 <= j < g.shape[1]:
                g[i, j] = doc.visible
        if self._count % self.every == 0:
            self.request()

    def request(self) -> None:
        """Estimate from what is gathered now (the worker picks the newest request)."""
        if not self._grids:
            return
        snap = {t: g.copy() for t, g in self._grids.items()}
        with self._lock:
            if self._stopped:
                return
            self._pending = (self._count, snap)
            self._cv.notify_all()

    # ------------------------------------------------------------------ the worker
    def _work(self) -> None:
        while True:
            with self._lock:
                while self._pending is None and not self._closing:
                    self._cv.wait()
                if self._pending is None:
                    return
                count, grids = self._pending
                self._pending = None
                self._busy = True
            try:
                for theta, V in grids.items():
                    self._estimate(count, theta, V)
            finally:
                with self._lock:
                    self._busy = False
                    self._cv.notify_all()

    _closing = False

    def _estimate(self, count: int, theta: float, V: np.ndarray) -> None:
        if int(np.isfinite(V).sum()) < self.min_points:
            return
        t0 = time.perf_counter()
        try:
            inc = self._incremental.get(theta)
            if inc is None:
                inc = IncrementalEstimator(float(self.step_deg), replace(self.options))
                self._incremental[theta] = inc
            est = inc.update(V)
        except Exception as exc:  # an estimate that fails must not touch the run
            msg = f"live estimate after {count} points (theta {theta:g}): {exc}"
            log.info(msg)
            self.errors.append(msg)
            return
        if est.profile is None:
            return
        prof = est.profile.normalised()
        res = LiveResult(
            count, theta, prof.x.copy(), prof.z.copy(), float(est.residual_rms),
            time.perf_counter() - t0,
        )  # fmt: skip
        with self._lock:
            if self._stopped:
                return
            self.results.append(res)
            publish = self.publish
        if publish is not None:
            publish(count, theta, res.x.tolist(), res.z.tolist(), res.residual_rms)

    def wait_idle(self, timeout: float = 30.0) -> bool:
        """Wait until no estimate is running or waiting (tests, replay)."""
        deadline = time.monotonic() + timeout
        with self._lock:
            while self._busy or self._pending is not None:
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cv.wait(left)
        return True

    def close(self, timeout: float = 30.0) -> None:
        """Stop the worker (an estimate in progress finishes first, unpublished if stopped)."""
        with self._lock:
            self._closing = True
            self._pending = None
            self._cv.notify_all()
        if self._thread is not None:
            self._thread.join(timeout)
            self._thread = None
