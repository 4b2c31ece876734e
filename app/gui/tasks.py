"""Blocking work (device I/O, dry runs, file reads) off the GUI thread, results back by signal.

``tasks.submit(fn, on_done, on_error)`` runs ``fn()`` on a small thread pool; ``on_done(result)``
or ``on_error(exception)`` then run in the GUI thread (a queued Qt signal). :meth:`close` waits
for running work and joins the threads.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any

from PySide6.QtCore import QObject, Signal

log = logging.getLogger(__name__)


class BackgroundTasks(QObject):
    """A thread pool whose completions are delivered in the thread that owns this object."""

    _done = Signal(object, object, object)  # callback, value, is_error

    def __init__(self, workers: int = 2, parent: QObject | None = None) -> None:
        super().__init__(parent)
        self._pool = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="gui-task")
        self._done.connect(self._deliver)
        self._closed = False
        self.pending = 0
        self._urgent: list[threading.Thread] = []

    def submit(
        self,
        fn: Callable[[], Any],
        on_done: Callable[[Any], None] | None = None,
        on_error: Callable[[BaseException], None] | None = None,
    ) -> Future | None:
        """Run ``fn`` in the pool; the callbacks run in the GUI thread. None once closed."""
        if self._closed:
            return None
        self.pending += 1

        def job() -> None:
            try:
                value = fn()
            except BaseException as exc:  # delivered to on_error (or logged)
                self._emit(on_error, exc, True)
                return
            self._emit(on_done, value, False)

        return self._pool.submit(job)

    def urgent(
        self,
        fn: Callable[[], Any],
        on_done: Callable[[Any], None] | None = None,
        on_error: Callable[[BaseException], None] | None = None,
    ) -> threading.Thread | None:
        """Run ``fn`` at once on a thread of its own, never queued behind pool work (a
        calibration step or a run's preparation may hold both pool threads): the emergency
        stop and the abort's lamp off. Callbacks as :meth:`submit`'s."""
        if self._closed:
            return None
        self.pending += 1

        def job() -> None:
            try:
                value = fn()
            except BaseException as exc:
                self._emit(on_error, exc, True)
                return
            self._emit(on_done, value, False)

        t = threading.Thread(target=job, name="gui-urgent", daemon=True)
        self._urgent = [u for u in self._urgent if u.is_alive()] + [t]
        t.start()
        return t

    def _emit(self, cb, value, is_error: bool) -> None:
        try:
            self._done.emit(cb, value, is_error)
        except RuntimeError:  # the QObject is gone (application closing)
            pass

    def _deliver(self, cb, value, is_error: bool) -> None:
        self.pending -= 1
        if cb is not None:
            cb(value)
        elif is_error:
            log.error("background task failed: %s", value)

    def close(self) -> None:
        """Wait for running tasks and join the threads (queued ones are cancelled)."""
        self._closed = True
        for t in self._urgent:
            t.join(30.0)
        self._pool.shutdown(wait=True, cancel_futures=True)
