"""The estimator off the GUI thread: one worker, the newest request per plane wins.

:meth:`EstimatorWorker.request` hands over a copy of a plane's V grid (cheap, GUI thread); a
dispatcher thread runs the estimator (incremental per plane, :mod:`app.gui.estimate_job`) —
by default in a separate *process* (one spawned worker, started at the first request), because
the estimator is CPU-bound Python that would otherwise hold the GIL for seconds and make the event
loop stutter
(docs/benchmarks.md, GUI) — and emits :attr:`finished` with an :class:`EstimateResult`. Qt
delivers that signal queued into the GUI thread (the worker object lives there), so slots never
run on the worker thread. Call :meth:`close` to stop the process and join the thread.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass

import numpy as np
from PySide6.QtCore import QObject, Signal

from estimation.estimator import Estimate, EstimateOptions

log = logging.getLogger(__name__)

#: Fewer measured samples than this in a plane: no estimate is attempted.
MIN_SAMPLES = 12


@dataclass
class EstimateResult:
    """The estimate of plane ``theta_deg`` from ``V`` (the grid it was made from) after
    ``point_count`` points; ``estimate`` None and ``error`` set when the estimator refused."""

    key: object
    theta_deg: float
    point_count: int
    step_deg: float
    V: np.ndarray
    estimate: Estimate | None
    error: str = ""
    seconds: float = 0.0


class EstimatorWorker(QObject):
    """Runs estimates in a background thread; ``finished(EstimateResult)`` in the GUI thread."""

    finished = Signal(object)

    def __init__(
        self,
        time_budget_s: float = 3.0,
        parent: QObject | None = None,
        use_process: bool = True,
    ) -> None:
        super().__init__(parent)
        self.options = EstimateOptions(time_budget_s=time_budget_s, uncertainty=False)
        self.use_process = use_process
        self._pool = None
        self._cond = threading.Condition()
        self._pending: dict[object, tuple] = {}
        self._closing = False
        self._busy = False
        self._thread = threading.Thread(target=self._loop, name="gui-estimator", daemon=True)
        self._thread.start()

    def request(
        self,
        theta_deg: float,
        V: np.ndarray,
        step_deg: float,
        point_count: int,
        key: object = None,
    ) -> bool:
        """Queue an estimate of ``V`` (copied); replaces a queued one with the same key.
        Returns False (and queues nothing) when the plane has too few samples."""
        if int(np.isfinite(V).sum()) < MIN_SAMPLES:
            return False
        k = key if key is not None else round(float(theta_deg), 6)
        with self._cond:
            if self._closing:
                return False
            self._pending[k] = (float(theta_deg), np.array(V, copy=True), step_deg, point_count)
            self._cond.notify()
        return True

    @property
    def idle(self) -> bool:
        with self._cond:
            return not self._pending and not self._busy

    def _loop(self) -> None:
        while True:
            with self._cond:
                while not self._pending and not self._closing:
                    self._cond.wait()
                if self._closing:
                    return
                key = next(iter(self._pending))
                theta, V, step, count = self._pending.pop(key)
                self._busy = True
            t0 = time.perf_counter()
            try:
                est = self._estimate(V, step, key)
                res = EstimateResult(key, theta, count, step, V, est)
            except Exception as exc:  # the estimator refuses data it cannot use: say why
                res = EstimateResult(key, theta, count, step, V, None, f"{exc}")
            res.seconds = time.perf_counter() - t0
            with self._cond:
                self._busy = False
                closing = self._closing
            if not closing:
                self.finished.emit(res)

    def _estimate(self, V: np.ndarray, step: float, key: object = None) -> Estimate:
        from app.gui.estimate_job import estimate_job

        if not self.use_process:
            return estimate_job(V, step, self.options, key)
        if self._pool is None:
            import multiprocessing as mp
            from concurrent.futures import ProcessPoolExecutor

            self._pool = ProcessPoolExecutor(1, mp_context=mp.get_context("spawn"))
        return self._pool.submit(estimate_job, V, step, self.options, key).result()

    def close(self, timeout_s: float = 30.0) -> None:
        """Stop the worker (an estimate in progress finishes first), its process and thread."""
        with self._cond:
            self._closing = True
            self._pending.clear()
            self._cond.notify_all()
        self._thread.join(timeout_s)
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None
