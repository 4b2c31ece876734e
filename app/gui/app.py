"""Start the desktop application: ``run_gui(...)`` behind ``microbrdf gui``.

``screenshot`` mode (for docs and CI, works with ``QT_QPA_PLATFORM=offscreen``): connect the
simulated instrument, start the plan, and once ``after_points`` points are in, pause, let the
estimator finish (≤ 10 s), grab the main window to the PNG, abort the run and exit 0.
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
    after_points: int = 100,
    timeout_s: float = 120.0,
) -> int:
    """Run the window (blocking); returns the exit status (2: bad input, 1: a failure)."""
    from PySide6.QtCore import QTimer

    from app.gui.main_window import MainWindow

    if config and not Path(config).is_file():
        raise InputError(f"{config}: config file not found")
    if session and not Path(session).is_file():
        raise InputError(f"{session}: session file not found")
    app = _application()
    win = MainWindow()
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
    app.exec()
    return status["code"]


def _screenshot_mode(win, png: Path, after_points: int, timeout_s: float, status: dict) -> None:
    from PySide6.QtCore import QTimer

    t0 = time.monotonic()
    state = {"phase": "connect", "t": t0}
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
            elif not win._connecting:
                fail(
                    "screenshot: the simulated instrument did not connect: "
                    + (win.messages[-1][2] if win.messages else "?")
                )
                return
        elif ph == "run":
            if win._starting:
                pass
            elif win.run is None:
                fail(
                    "screenshot: the run did not start: "
                    + (win.messages[-1][2] if win.messages else "?")
                )
                return
            elif win.points_seen >= after_points or not win.run.active:
                win.pause_run()
                win._request_estimates(force=True)
                state["phase"], state["t"] = "estimate", now
        elif ph == "estimate":
            have = bool(win.views.results)
            if (have and win.estimator.idle) or now - state["t"] > 10.0:
                win.views.redraw(force=True)
                state["phase"], state["t"] = "grab", now
        elif ph == "grab":
            png.parent.mkdir(parents=True, exist_ok=True)
            if not win.grab().save(str(png)):
                fail(f"{png}: cannot write the screenshot")
                return
            print(f"screenshot of {win.points_seen} points written to {png}")
            win.abort_run()
            state["phase"] = "close"
        elif ph == "close":
            if win.run is None or not win.run.active:
                win.close()
                return
        QTimer.singleShot(50, win, step)

    QTimer.singleShot(50, win, step)
