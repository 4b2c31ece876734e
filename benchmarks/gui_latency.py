"""GUI event-loop latency during a simulated run (target: ≤ 50 ms at 50 points per second).

Starts the main window offscreen, connects the real simulated instrument (emulators on real
ports, real drivers), paces the run to ``--rate`` points per second (the settle wait advances the
simulated clock, then sleeps until the next tick) and measures, for ``--seconds`` of the run,
how late a 10 ms QTimer fires (its interval minus 10 ms): that is the time the event loop was
busy elsewhere (document slots, redraws, estimate results). Also printed: the points per second
achieved, the redraw rate and the mean redraw time.

    QT_QPA_PLATFORM=offscreen .venv/bin/python benchmarks/gui_latency.py [--rate 50] [--seconds 10]
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import threading
import time
from dataclasses import replace
from pathlib import Path

os.environ.setdefault("QT_QPA_PLATFORM", "offscreen")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from common.blas import pin_blas  # noqa: E402

pin_blas()

import numpy as np  # noqa: E402
from PySide6.QtCore import QSettings, Qt, QTimer  # noqa: E402
from PySide6.QtWidgets import QApplication  # noqa: E402


class Pacer:
    """A settle wait that lets the simulated time pass, then holds the engine to ``rate``/s."""

    def __init__(self, rate: float, advance) -> None:
        self.period = 1.0 / rate
        self.advance = advance
        self.next: float | None = None
        self.lock = threading.Lock()

    def __call__(self, seconds: float) -> None:
        if self.advance is not None:
            self.advance(seconds)
        with self.lock:
            now = time.perf_counter()
            self.next = now if self.next is None else max(self.next + self.period, now)
            wait = self.next - now
        if wait > 0:
            time.sleep(wait)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rate", type=float, default=50.0, help="points per second")
    ap.add_argument("--seconds", type=float, default=10.0, help="measuring time")
    ap.add_argument("--plan", default="paper@2")
    args = ap.parse_args()

    from app.gui.main_window import MainWindow

    app = QApplication.instance() or QApplication([])
    tmp = Path(tempfile.mkdtemp(prefix="microbrdf-gui-bench-"))
    os.environ["MICROBRDF_DATA_DIR"] = str(tmp / "data")
    msgs: list = []
    w = MainWindow(
        settings=QSettings(str(tmp / "gui.ini"), QSettings.Format.IniFormat),
        message_fn=lambda *m: msgs.append(m),
        session_dir=tmp / "sessions",
    )
    w.resize(1600, 1000)
    w.show()
    w.plan_panel.select_builtin(args.plan)
    w.connect_instrument(True, "")

    def spin_until(cond, timeout: float) -> bool:
        t_end = time.monotonic() + timeout
        while not cond() and time.monotonic() < t_end:
            app.processEvents()
            time.sleep(0.002)
        return cond()

    if not spin_until(lambda: w.link is not None, 20):
        print("could not connect the simulated instrument:", msgs, file=sys.stderr)
        return 1
    clock = getattr(w.link.instrument, "clock", None)
    pacer = Pacer(args.rate, getattr(clock, "advance", None))
    w.settings_hook = lambda s: replace(s, sleep=pacer)
    w.start_run()
    if not spin_until(lambda: w.run is not None and w.points_seen >= 20, 30):
        print("the run did not start:", msgs, file=sys.stderr)
        return 1

    stamps: list[float] = []
    timer = QTimer(w)
    timer.setTimerType(Qt.TimerType.PreciseTimer)
    timer.setInterval(10)
    timer.timeout.connect(lambda: stamps.append(time.perf_counter()))
    p0, r0, rs0 = w.points_seen, w.redraws, w.redraw_s
    t0 = time.perf_counter()
    timer.start()
    spin_end = t0 + args.seconds
    while time.perf_counter() < spin_end and w.run.active:
        app.processEvents()
        time.sleep(0.001)  # an idle event loop: what QApplication.exec() would do
    timer.stop()
    elapsed = time.perf_counter() - t0
    points = w.points_seen - p0
    redraws = w.redraws - r0
    redraw_ms = 1000 * (w.redraw_s - rs0) / max(redraws, 1)
    w.abort_run()
    spin_until(lambda: not w.run.active, 20)
    w.shutdown()

    lat = (np.diff(stamps) - 0.010) * 1000.0
    lat = np.maximum(lat, 0.0)
    print(f"GUI event-loop latency during a simulated run ({args.plan}, paced {args.rate:g}/s)")
    print(f"  points: {points} in {elapsed:.1f} s = {points / elapsed:.1f} points/s")
    print(f"  redraws: {redraws} = {redraws / elapsed:.1f} /s, mean {redraw_ms:.1f} ms each")
    print(
        f"  10 ms timer lateness: mean {lat.mean():.1f} ms, median {np.median(lat):.1f} ms, "
        f"p95 {np.percentile(lat, 95):.1f} ms, p99 {np.percentile(lat, 99):.1f} ms, "
        f"max {lat.max():.1f} ms ({len(lat)} ticks)"
    )
    ok = np.percentile(lat, 99) <= 50.0
    print(f"  target p99 <= 50 ms: {'met' if ok else 'NOT met'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
