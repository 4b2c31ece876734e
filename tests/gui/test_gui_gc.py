"""Garbage cycles are collected in the GUI thread while a window lives (app/gui/gui_gc.py): the
cure for the deadlock of PySide destroying a QObject in the engine thread."""

from __future__ import annotations

import gc
import threading

from app.gui.gui_gc import GuiThreadCollector


class _Cycle:
    """A reference cycle that records the thread which finally frees it."""

    freed_in: list[str] = []

    def __init__(self) -> None:
        self.me = self

    def __del__(self) -> None:
        _Cycle.freed_in.append(threading.current_thread().name)


def test_cycles_made_and_dropped_in_a_worker_are_collected_in_the_gui_thread(qtbot):
    was = gc.isenabled()
    gc.collect()
    collector = GuiThreadCollector(interval_ms=60_000)  # its timer left out: check() by hand
    try:
        assert not gc.isenabled()
        _Cycle.freed_in.clear()

        def worker() -> None:
            # dropped at once: only the cyclic collector frees them, and 2000 of them cross
            # its first threshold (700), where the automatic collector would run here
            for _ in range(2000):
                _Cycle()

        t = threading.Thread(target=worker, name="engine-like")
        t.start()
        t.join()
        assert _Cycle.freed_in == []  # the worker's allocations collected nothing
        # what the collector's GUI-thread timer calls: the first generation's threshold crossed
        assert collector.check() >= 0
        assert len(_Cycle.freed_in) == 2000
        assert set(_Cycle.freed_in) == {threading.main_thread().name}
    finally:
        collector.stop()
    assert gc.isenabled() == was
