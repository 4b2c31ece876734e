"""Start the desktop application: ``run_gui(...)`` behind ``microbrdf gui``.

Headless mode (for docs, CI and the comparison with ``acquire``; works with
``QT_QPA_PLATFORM=offscreen``): ``--screenshot PNG`` connects the simulated instrument (with
``--sample PROFILE.csv`` in the beam), starts the plan (into ``--out SESSION.h5`` when given)
and, once ``after_points`` points are in, pauses, lets the live estimator finish (≤ 10 s), grabs
the main window (at least 1280 × 800) to the PNG, aborts the run and exits 0. With
``after_points`` ``"end"`` the plan runs to its end (the final estimate included), the window is
grabbed once the session is closed, and the exit status is 0 when the run succeeded.
"""

from __future__ import annotations

import logging
import sys
import time
from pathlib import Path

from estimation.errors import InputError

log = logging.getLogger("app.gui")


def _application():
    from PySide6.QtWidgets import QApplication

    app = QApplication.instance()
    if app is None:
        app = QApplication(sys.argv[:1])
        app.setOrganizationName("microbrdf")
        app.setApplicationName("microbrdf")
    return app


def run_gui(
    session: str | None = None,
    *,
    simulated: bool = False,
    config: str | None = None,
    plan: str = "paper@5",
    screenshot: str | None = None,
    after_points: int | str = 100,
    timeout_s: float = 120.0,
    sample: str | None = None,
    out: str | None = None,
) -> int:
    """Run the window (blocking); returns the exit status (2: bad input, 1: a failure)."""
    from functools import partial

    from common.blas import pin_blas

    pin_blas()

    from PySide6.QtCore import QTimer

    from app.gui.main_window import MainWindow, default_instrument_factory

    if config and not Path(config).is_file():
        raise InputError(f"{config}: config file not found")
    if session and not Path(session).is_file():
        raise InputError(f"{session}: session file not found")
    if sample and not Path(sample).is_file():
        raise InputError(f"{sample}: sample profile not found")
    if out and Path(out).exists():
        raise InputError(f"{out}: session file exists (choose another name)")
    app = _application()
    win = MainWindow(instrument_factory=partial(default_instrument_factory, sample=sample))
    if out:
        win.next_session_path = Path(out).resolve()
    win.show()
    if config:
        win.instrument_panel.config_path.setText(config)
        (win.instrument_panel.sim if simulated else win.instrument_panel.real).setChecked(True)
    if plan:
        win.plan_panel.select_builtin(plan)
    status = {"code": 0}
    if screenshot:
        simulated = True
        _screenshot_mode(win, Path(screenshot), after_points, timeout_s, status)
    elif simulated or config:
        win.connect_instrument(simulated, config or "")
    if session and not screenshot:
        QTimer.singleShot(0, win, lambda: win.open_session(session))
    restore = _close_on_signals(win, status)
    try:
        app.exec()
    finally:
        restore()
    return status["code"]


def _close_on_signals(win, status: dict):
    """SIGTERM and SIGINT close the window as its Quit does: the run is aborted (lamp off, arms
    parked) and the session closed with its status, never left 'running'; exit status 130.
    Python runs signal handlers only between bytecodes, so a timer gives it the chance while
    Qt's event loop waits. Returns the function that puts the old handlers back."""
    import signal

    from PySide6.QtCore import QTimer

    def on_signal(signum, _frame) -> None:
        log.warning("%s: closing (the run is aborted safely)", signal.Signals(signum).name)
        status["code"] = 130
        QTimer.singleShot(0, win, win.close)

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGTERM, signal.SIGINT)}
    tick = QTimer(win)
    tick.timeout.connect(lambda: None)
    tick.start(200)

    def restore() -> None:
        tick.stop()
        for s, h in old.items():
            signal.signal(s, h)

    return restore


#: The smallest window a screenshot is grabbed at (a 1280 x 800 laptop screen).
SHOT_SIZE = (1280, 800)


def _screenshot_mode(
    win, png: Path, after_points: int | str, timeout_s: float, status: dict
) -> None:
    from PySide6.QtCore import QTimer

    to_end = after_points == "end"
    t0 = time.monotonic()
    state = {"phase": "connect", "t": t0}
    w, h = win.width(), win.height()
    if w < SHOT_SIZE[0] or h < SHOT_SIZE[1]:
        win.resize(max(w, SHOT_SIZE[0]), max(h, SHOT_SIZE[1]))
    win.connect_instrument(
        True,
        win.instrument_panel.config_path.text().strip()
        if win.instrument_panel.real.isChecked()
        else "",
    )

    def fail(text: str) -> None:
        print(f"microbrdf gui: {text}", file=sys.stderr)
        status["code"] = 1
        win.close()

    def step() -> None:
        now = time.monotonic()
        if now - t0 > timeout_s:
            fail(f"screenshot: gave up after {timeout_s:g} s in phase {state['phase']}")
            return
        ph = state["phase"]
        if ph == "connect":
            if win.link is not None:
                win.start_run()
                state["phase"] = "run"
            elif not win.instrument_ctl.connecting:
                fail(
                    "screenshot: the simulated instrument did not connect: "
                    + (win.messages[-1][2] if win.messages else "?")
                )
                return
        elif ph == "run":
            if win.run_ctl.preparing is not None:
                pass
            elif win.run is None:
                fail(
                    "screenshot: the run did not start: "
                    + (win.messages[-1][2] if win.messages else "?")
                )
                return
            elif to_end:
                if win.last_stop is not None and win.run_closed:
                    state["phase"], state["t"] = "estimate", now
            elif win.points_seen >= int(after_points) or not win.run.active:
                win.pause_run()
                win.live.request()
                state["phase"], state["t"] = "estimate", now
        elif ph == "estimate":
            have = bool(win.views.results)
            if (have and win.live.idle) or now - state["t"] > 10.0:
                win.views.redraw(force=True)
                state["phase"], state["t"] = "grab", now
        elif ph == "grab":
            png.parent.mkdir(parents=True, exist_ok=True)
            if not win.grab().save(str(png)):
                fail(f"{png}: cannot write the screenshot")
                return
            print(f"screenshot of {win.points_seen} points written to {png}")
            if to_end:
                stop = win.last_stop
                if stop.exit_status != "success":
                    fail(f"run {stop.exit_status}: {stop.reason}")
                    return
            else:
                win.abort_run()
            state["phase"] = "close"
        elif ph == "close":
            if win.run is None or not win.run.active:
                win.close()
                return
        QTimer.singleShot(50, win, step)

    QTimer.singleShot(50, win, step)
