"""Cyclic garbage collection in the GUI thread only.

Python's cyclic collector runs in whichever thread happens to allocate when a generation's
threshold is crossed. When that is the run engine's thread and the garbage holds Qt objects (a
closed dialog, a replaced plot item, the previous session's views), PySide destroys a QObject
outside the GUI thread: ``QObject::~QObject`` takes Qt's connection lock, then waits for the GIL,
while the GUI thread, holding the GIL, waits for that lock — a deadlock seen on the CI machine
(gdb: the engine thread in ``subtype_dealloc`` → ``QObject::~QObject`` → ``PyGILState_Ensure``;
the GUI thread in ``BindingManager::runDeletionInMainThread`` → ``QBasicMutex::lockInternal``).

:class:`GuiThreadCollector` turns the automatic collector off while a window lives and collects
from a GUI-thread timer instead, by the same generation thresholds (the recipe of PyQt
applications with worker threads). Reference counting is unaffected: only cycles wait for the
timer.
"""

from __future__ import annotations

import gc

from PySide6.QtCore import QObject, QTimer


class GuiThreadCollector(QObject):
    """While alive (until :meth:`stop`), garbage cycles are collected in this object's thread
    (the GUI thread) every ``interval_ms``, never in a worker thread."""

    def __init__(self, parent: QObject | None = None, interval_ms: int = 500) -> None:
        super().__init__(parent)
        self._was_enabled = gc.isenabled()
        gc.disable()
        self._timer = QTimer(self)
        self._timer.timeout.connect(self.check)
        self._timer.start(int(interval_ms))

    def check(self) -> int:
        """Collect the oldest generation whose threshold is crossed; returns it (−1: none)."""
        counts, thresholds = gc.get_count(), gc.get_threshold()
        gen = -1
        for g in (2, 1, 0):
            if counts[g] > thresholds[g]:
                gen = g
                break
        if gen >= 0:
            gc.collect(gen)
        return gen

    def stop(self) -> None:
        """Stop the timer, collect everything here, and give the automatic collector back."""
        self._timer.stop()
        gc.collect()
        if self._was_enabled:
            gc.enable()
