"""The live estimate: a document-stream consumer that re-estimates the cross-section as points come.

One class for the command line, the GUI and replay. Subscribe a :class:`LiveEstimator` to a run
engine (or a session replay). It puts every point document's V on a
:class:`app.run.vgrid.VGrid` (repeated points averaged). Every ``every`` points it hands a copy of
the grids to ONE worker thread, which estimates each plane
(:func:`app.run.estimate_job.estimate_job`, incremental: the last join is kept while the main
faces stay the same) — in this process, or with ``process=True`` in one spawned worker process
(the GUI: the estimator is CPU-bound Python that would hold the GIL and make the event loop
stutter) — and publishes each result with ``publish(point_count, theta_deg, x, z, residual_rms)``
(the engine's :meth:`app.engine.RunEngine.publish_estimate`: an estimate document the session
stores) and hands it to every ``on_result`` callback (the GUI's Qt bridge).

:meth:`finish` (the engine runs it after the last point, before its stop document) makes the
final estimate of all points with the full estimator, the same call as ``estimate SESSION.h5``,
so the live, the offline and the replayed final estimates are the same.

The consumer never blocks the engine: a point costs one array store; a snapshot is a copy of the
grids; if the worker is still busy the newest snapshot replaces any waiting one (estimates are
skipped, never queued up). Nothing is published after the stop document.
"""

from __future__ import annotations

import logging
import math
import threading
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from app.documents import DocumentRouter, PointDoc, StartDoc, StopDoc
from app.plans.loader import parse_plan
from app.run.vgrid import VGrid
from estimation.errors import InputError
from estimation.estimator import Estimate, EstimateOptions

log = logging.getLogger(__name__)

Publish = Callable[[int, float, list[float], list[float], float], object]

#: Fewer V samples than this in a plane: no estimate is attempted.
MIN_SAMPLES = 12


@dataclass
class LiveResult:
    """One finished estimate of plane ``theta_deg`` after ``point_count`` points: the profile
    (unit width), ``V`` (the grid it was made from), the estimator's ``estimate`` (None and
    ``error`` set when the estimator refused), ``final`` (made by :meth:`LiveEstimator.finish`)."""

    point_count: int
    theta_deg: float
    x: np.ndarray
    z: np.ndarray
    residual_rms: float
    seconds: float
    V: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))
    estimate: Estimate | None = None
    error: str = ""
    final: bool = False
    key: object = None
    step_deg: float = math.nan


@dataclass
class _Request:
    count: int
    grids: dict[float, np.ndarray]
    step: float
    key: object
    publish: bool
    final: bool = False


class LiveEstimator(DocumentRouter):
    """See the module docstring. ``step_deg`` None: taken from the start document's plan.
    ``min_points``: V samples a plane needs before it is estimated."""

    def __init__(
        self,
        publish: Publish | None,
        every: int = 500,
        step_deg: float | None = None,
        options: EstimateOptions | None = None,
        min_points: int = MIN_SAMPLES,
        process: bool = False,
    ) -> None:
        if every < 1:
            raise ValueError("every must be >= 1")
        self.publish = publish
        self.every = int(every)
        self.step_deg = step_deg
        self.options = options or EstimateOptions(time_budget_s=5.0, uncertainty=False)
        self.min_points = int(min_points)
        self.process = bool(process)
        self.on_result: list[Callable[[LiveResult], object]] = []
        self.results: list[LiveResult] = []  # the published ones (stream and final)
        self.errors: list[str] = []
        self.grid: VGrid | None = None
        self._count = 0  # points seen (the preloaded ones of a resumed session included)
        self._stream = "stream"
        self._lock = threading.Lock()
        self._cv = threading.Condition(self._lock)
        self._pending: _Request | None = None
        self._browse: _Request | None = None
        self._busy = False
        self._stopped = False
        self._closing = False
        self._thread: threading.Thread | None = None
        self._pool = None
        if step_deg is not None:
            self._set_step(step_deg)

    @property
    def point_count(self) -> int:
        return self._count

    def _set_step(self, step: float | None) -> None:
        self.step_deg = None
        self.grid = None
        if step is None or not math.isfinite(step):
            return
        try:
            self.grid = VGrid(step)
        except InputError:
            log.warning("live estimate off: step %s does not divide 180", step)
            return
        self.step_deg = float(step)

    def reset(self, step_deg: float | None) -> None:
        """Forget the last stream (a new run): an empty grid of ``step_deg``, no count; an
        estimate still running for the old stream is never published into the new one."""
        with self._lock:
            self._pending = self._browse = None
            self._stopped = False
            self._stream = uuid.uuid4().hex
            self.results = []
        self._count = 0
        self._set_step(step_deg)

    def preload(self, points: np.ndarray) -> None:
        """The points a resumed session already holds (its point rows), before the run starts:
        the estimates then see, and count, every point of the session."""
        if self.grid is None:
            return
        self.grid.add_points(points)
        self._count += len(points)

    # ------------------------------------------------------------------ the stream
    def start(self, doc: StartDoc) -> None:
        """A new stream: the step from the plan when none was given."""
        if self.grid is None and self.step_deg is None:
            try:
                step = parse_plan(doc.plan_toml, "plan").step_deg
            except InputError:
                step = math.nan
            self._set_step(step)
        with self._lock:
            self._stopped = False
            self._stream = doc.uid

    def point(self, doc: PointDoc) -> None:
        """A point's V on the grid; every ``every`` points an estimate is asked for."""
        self._count += 1
        if self.grid is not None:
            self.grid.add(doc.theta_deg, doc.phi_i_deg, doc.phi_r_deg, doc.visible, doc.status)
        if self._count % self.every == 0:
            self.request()

    def stop(self, doc: StopDoc) -> None:
        """The stream ended: nothing more is published (the waiting snapshot is dropped)."""
        with self._lock:
            self._stopped = True
            self._pending = None
            self._cv.notify_all()

    def _snapshot(self) -> dict[float, np.ndarray]:
        return self.grid.grids() if self.grid is not None else {}

    def request(self) -> None:
        """Estimate (and publish) from what is gathered now (the worker picks the newest)."""
        snap = self._snapshot()
        if not snap:
            return
        self._submit(_Request(self._count, snap, float(self.step_deg), self._stream, True))

    def estimate_now(self, grid: VGrid, point_count: int, key: object, final: bool = False) -> None:
        """Estimate ``grid`` without publishing (the GUI browsing a session's timeline): the
        result reaches only the ``on_result`` callbacks; a newer call replaces a waiting one.
        ``final``: the full estimator (a whole session: the same as ``estimate SESSION.h5``)."""
        snap = grid.grids()
        if not snap:
            return
        req = _Request(int(point_count), snap, grid.step_deg, key, False, final)
        with self._lock:
            if self._closing:
                return
            self._browse = req
            self._ensure_thread()
            self._cv.notify_all()

    def _submit(self, req: _Request) -> None:
        with self._lock:
            if self._stopped or self._closing:
                return
            if self._pending is not None and self._pending.final:
                return  # the final estimate is already waiting
            self._pending = req
            self._ensure_thread()
            self._cv.notify_all()

    def finish(self, timeout: float = 120.0) -> bool:
        """The final estimate of all points (full estimator), published; waits for it (the
        engine calls this after the last point, before its stop document)."""
        snap = self._snapshot()
        if snap:
            self._submit(
                _Request(self._count, snap, float(self.step_deg), self._stream, True, True)
            )
        return self.wait_idle(timeout)

    # ------------------------------------------------------------------ the worker
    def _ensure_thread(self) -> None:
        if self._thread is None:
            self._thread = threading.Thread(target=self._work, name="live-estimate", daemon=True)
            self._thread.start()

    def _work(self) -> None:
        while True:
            with self._lock:
                while self._pending is None and self._browse is None and not self._closing:
                    self._cv.wait()
                if self._closing:
                    return
                if self._pending is not None:
                    req, self._pending = self._pending, None
                else:
                    req, self._browse = self._browse, None
                self._busy = True
            try:
                for theta, V in req.grids.items():
                    self._estimate(req, theta, V)
            finally:
                with self._lock:
                    self._busy = False
                    self._cv.notify_all()

    def _run_job(self, V: np.ndarray, step: float, key: object, final: bool) -> Estimate:
        from app.run.estimate_job import estimate_job

        if not self.process:
            return estimate_job(V, step, self.options, key, final)
        if self._pool is None:
            import multiprocessing as mp
            from concurrent.futures import ProcessPoolExecutor

            from common.blas import pin_blas

            self._pool = ProcessPoolExecutor(
                1, mp_context=mp.get_context("spawn"), initializer=pin_blas
            )
        return self._pool.submit(estimate_job, V, step, self.options, key, final).result()

    def _estimate(self, req: _Request, theta: float, V: np.ndarray) -> None:
        if int(np.isfinite(V).sum()) < self.min_points:
            return
        t0 = time.perf_counter()
        empty = np.zeros(0)
        try:
            est = self._run_job(V, req.step, (req.key, theta), req.final)
            error = "" if est.profile is not None else "no facets found"
        except Exception as exc:  # an estimate that fails must not touch the run
            if self._closing:  # its process stopped by close()
                return
            est, error = None, " ".join(str(exc).split()) or type(exc).__name__
            msg = f"live estimate after {req.count} points (theta {theta:g}): {error}"
            log.info(msg)
            self.errors.append(msg)
        x = z = empty
        rms = math.nan
        if est is not None and est.profile is not None:
            prof = est.profile.normalised()
            x, z, rms = prof.x.copy(), prof.z.copy(), float(est.residual_rms)
        res = LiveResult(
            req.count, theta, x, z, rms, time.perf_counter() - t0, V, est, error, req.final,
            req.key, req.step,
        )  # fmt: skip
        with self._lock:
            if self._closing:
                return
            stopped = self._stopped
            keep = req.publish and not stopped and len(x) > 0 and req.key == self._stream
            publish = self.publish if keep else None
            if keep:
                self.results.append(res)
        if req.publish and not keep and (stopped or req.key != self._stream):
            return
        for cb in list(self.on_result):
            cb(res)
        if publish is not None:
            publish(req.count, theta, x.tolist(), z.tolist(), rms)

    def wait_idle(self, timeout: float = 30.0) -> bool:
        """Wait until no estimate is running or waiting (tests, replay, the end of a run)."""
        deadline = time.monotonic() + timeout
        with self._lock:
            while self._busy or self._pending is not None or self._browse is not None:
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cv.wait(left)
        return True

    @property
    def idle(self) -> bool:
        with self._lock:
            return not (self._busy or self._pending is not None or self._browse is not None)

    def close(self, timeout: float = 30.0) -> None:
        """Stop the worker and its process. An estimate in progress in the process is stopped
        (its result would not be published: closing the window does not wait for it); one in
        this process (``process=False``) finishes first, unpublished."""
        with self._lock:
            self._closing = True
            self._pending = self._browse = None
            self._cv.notify_all()
        if self._pool is not None:
            for proc in list(getattr(self._pool, "_processes", {}).values()):
                proc.terminate()
        if self._thread is not None:
            self._thread.join(timeout)
            self._thread = None
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None
