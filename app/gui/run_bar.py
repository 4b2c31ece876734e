"""The run bar: Start (F5), Pause/Resume (Space), Abort (Esc), the red EMERGENCY STOP (Ctrl+E),
the progress bar and the state line (:class:`RunBar`, widgets and shortcuts), and its
controller (:class:`RunBarController`): the phase and the line from the other controllers, and
Pause, Abort and EMERGENCY STOP routed to whatever goes on."""

from __future__ import annotations

import logging
from typing import Any

from PySide6.QtCore import QObject, Qt, Signal
from PySide6.QtGui import QAction, QKeySequence
from PySide6.QtWidgets import QLabel, QProgressBar, QPushButton, QToolBar, QWidget

log = logging.getLogger("app.gui")

ESTOP_STYLE = (
    "QPushButton { background: #d00000; color: white; font-weight: bold; padding: 4px 14px; "
    "border-radius: 4px; } QPushButton:pressed { background: #800000; } "
    "QPushButton:disabled { background: #e8a0a0; }"
)


class RunBar(QToolBar):
    """See the module docstring; the actions are added to ``window`` too (window shortcuts)."""

    def __init__(self, window: QWidget) -> None:
        super().__init__("Run", window)
        self.setObjectName("run-toolbar")
        self.setMovable(False)

        def action(text: str, key: str, tip: str) -> QAction:
            a = QAction(text, window)
            a.setShortcut(QKeySequence(key))
            a.setShortcutContext(Qt.ShortcutContext.WindowShortcut)
            a.setToolTip(f"{tip} ({QKeySequence(key).toString()})")
            window.addAction(a)
            return a

        self.act_start = action("Start", "F5", "start the plan")
        self.act_pause = action("Pause", "Space", "pause / resume")
        self.act_resume = QAction("Resume", window)
        self.act_abort = action("Abort", "Esc", "abort: lamp off, arms parked")
        self.act_estop = action("Emergency stop", "Ctrl+E", "emergency stop")
        for a in (self.act_start, self.act_pause, self.act_abort):
            self.addAction(a)
        self.addSeparator()
        self.estop_btn = QPushButton("EMERGENCY STOP")
        self.estop_btn.setToolTip("halt motion and switch the lamp off now (Ctrl+E)")
        self.estop_btn.setStyleSheet(ESTOP_STYLE)
        self.addWidget(self.estop_btn)
        self.addSeparator()
        self.progress = QProgressBar()
        self.progress.setMinimumWidth(260)
        self.progress.setFormat("%v / %m points to measure")
        self.addWidget(self.progress)
        self.state_label = QLabel("  idle")
        self.state_label.setMinimumWidth(320)
        self.addWidget(self.state_label)

    def actions_for_menu(self) -> tuple[QAction, ...]:
        return (self.act_start, self.act_pause, self.act_resume, self.act_abort, self.act_estop)

    def show_state(self, text: str) -> None:
        text = f"  {text}"
        if self.state_label.text() != text:
            self.state_label.setText(text)

    def show_progress(self, done: int, total: int, what: str = "points to measure") -> None:
        fmt = f"%v / %m {what}"
        if self.progress.format() != fmt:
            self.progress.setFormat(fmt)
        self.progress.setMaximum(max(total, 1))
        self.progress.setValue(done)

    def set_controls(
        self, *, start: bool, pause: bool, paused: bool, abort: bool, estop: bool
    ) -> None:
        self.act_start.setEnabled(start)
        self.act_pause.setEnabled(pause)
        self.act_resume.setEnabled(paused)
        self.act_pause.setText("Resume" if paused else "Pause")
        self.act_abort.setEnabled(abort)
        self.estop_btn.setEnabled(estop)
        self.act_estop.setEnabled(estop)


BUSY = ("connecting", "calibrating", "preparing", "running", "paused", "aborting")


class RunBarController(QObject):
    """What goes on, from the controllers: :meth:`phase`, the run bar's line and controls,
    and Pause, Abort and EMERGENCY STOP routed to whatever goes on (a connection, a
    calibration step, a run's preparation, a run, a replay; otherwise the instrument's halt).

    ``instrument``, ``calibration``, ``run``, ``replay``: the window's controllers
    (:mod:`app.gui.instrument_controller` …); :attr:`controls` tells the tabs whether an
    instrument is connected and whether something holds it."""

    controls = Signal(bool, bool)  # connected, busy

    def __init__(
        self, bar: RunBar, instrument: Any, calibration: Any, run: Any, replay: Any,
        parent: QObject | None = None,
    ) -> None:  # fmt: skip
        super().__init__(parent)
        self.bar, self.instrument, self.calibration = bar, instrument, calibration
        self.run, self.replay = run, replay
        #: what the last Abort or EMERGENCY STOP ended outside a run ('' : nothing yet)
        self.last_abort = ""
        self._shown_phase: str | None = None
        for c in (instrument, calibration, run):
            c.changed.connect(self.refresh)
        for c in (instrument.halted, calibration.aborted, run.aborted):
            c.connect(self.aborted)
        replay.play_btn.toggled.connect(lambda on: self.clear_abort() if on else None)
        instrument.devices_busy = lambda: self.phase() in BUSY[1:]
        bar.act_pause.triggered.connect(self.toggle_pause)
        bar.act_resume.triggered.connect(self.resume)
        bar.act_abort.triggered.connect(self.abort)
        bar.act_estop.triggered.connect(self.emergency_stop)
        bar.estop_btn.clicked.connect(self.emergency_stop)

    # ------------------------------------------------------------ what goes on
    def phase(self) -> str:
        """connecting, calibrating, preparing, running, paused, aborting, replaying or idle."""
        return (
            self.instrument.phase()
            or self.calibration.phase()
            or self.run.phase()
            or ("replaying" if self.replay.playing() else "idle")
        )

    def status_text(self) -> str:
        """The run bar's line: what goes on now, never a stale state."""
        ins, run = self.instrument, self.run
        text = ins.status_text() or self.calibration.status_text() or run.status_text()
        if text:
            return text
        if self.last_abort:
            return f"aborted: {self.last_abort}"
        if self.replay.active:
            return self.replay.status_text()
        return run.status_text(active_only=False) or ins.idle_text()

    def update_status(self) -> None:
        phase = self.phase()
        if phase != self._shown_phase:
            self._shown_phase = phase
            self.update_controls()
        self.bar.show_state(self.status_text())
        live = self.run.run
        if self.replay.active and self.replay.source is not None:  # the replay's, not a run's
            self.bar.show_progress(self.replay.timeline.value(), len(self.replay.source),
                                   "stored points")  # fmt: skip
        elif live is not None and live.engine is not None:
            p = live.progress()
            self.bar.show_progress(p.done, p.total)

    def update_controls(self) -> None:
        connected, phase = self.instrument.link is not None, self.phase()
        busy = phase in BUSY
        hook = self.calibration.hook
        self.bar.set_controls(
            start=connected and not busy,
            pause=phase in ("running", "paused", "calibrating", "preparing"),
            paused=self.run.paused() or (hook is not None and hook.paused),
            # Abort stops whatever goes on, and outside a run makes a connected instrument safe
            abort=(busy and phase != "aborting") or phase == "replaying" or connected,
            estop=connected or self.instrument.connecting,
        )
        self.controls.emit(connected, busy)

    def refresh(self) -> None:
        self.update_controls()
        self.update_status()

    def aborted(self, text: str) -> None:
        """An Abort or EMERGENCY STOP ended something outside a run: the run bar says so."""
        self.last_abort = text
        self.refresh()

    def clear_abort(self) -> None:
        self.last_abort = ""

    # ------------------------------------------------------------ the buttons
    def toggle_pause(self) -> None:
        hook = self.calibration.hook or self.run.hook()
        paused = hook.paused if hook is not None else self.run.paused()
        (self.resume if paused else self.pause)()

    def pause(self) -> None:
        if self.calibration.hook is not None:  # the step holds at its next device command
            self.calibration.hook.pause()
            self.refresh()
        self.run.pause()

    def resume(self) -> None:
        if self.calibration.hook is not None:
            self.calibration.hook.resume()
            self.refresh()
        self.run.resume()

    def abort(self) -> None:
        """Abort whatever goes on: a run (lamp off, arms parked), its preparation (no run
        starts), a calibration step, a connection (made safe once it answers), a replay;
        outside a run the lamp is switched off and motion halted, both read back."""
        phase = self.phase()
        log.warning("Abort (%s)", phase)
        if phase == "connecting":
            self.instrument.stop_when_connected(
                "abort", "aborted while connecting",
                "aborting: the instrument is made safe once connected",
            )  # fmt: skip
            self.update_status()
            return
        hook = self.calibration.hook
        if hook is not None:
            hook.abort("calibration aborted by the user")
        if not self.run.abort() and hook is None:
            reason = "abort"
            if phase == "replaying":
                reason = f"replay stopped at point {self.replay.stop_play()}"
            self.instrument.halt(reason, emergency=False)
        self.update_controls()

    def emergency_stop(self) -> None:
        """Halt motion and switch the lamp off now, through the engine (it stops the run,
        calibration step or preparation holding the devices first, without parking), on a
        thread of its own: never blocks the GUI, never waits behind other work."""
        log.warning("EMERGENCY STOP")
        ins = self.instrument
        if ins.connecting:
            ins.stop_when_connected(
                "emergency",
                "emergency stop while connecting",
                "emergency stop: the instrument is halted once connected",
            )
            self.update_status()  # fmt: skip
            return
        hook = self.calibration.hook
        if hook is not None:
            hook.mark("emergency stop", emergency=True)
        preparing = self.run.preparing is not None
        self.run.emergency()
        in_run = self.run.active and not preparing
        if self.replay.playing():
            self.replay.stop_play()
        what = "run not started: " if preparing else (f"{hook.what}: " if hook else "")
        ins.halt("emergency stop", emergency=True, report=not in_run, what=what)
        self.update_controls()
