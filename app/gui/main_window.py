"""The main window: the run bar, five tabs (Instrument, Plan, Views, Calibration, Session), the
Log dock and the menus, composed of controllers that each do one job:

- :class:`app.gui.instrument_controller.InstrumentController`: connect, device status, commands;
- :class:`app.gui.plan_controller.PlanController`: the plan, its dry run, the check at Start;
- :class:`app.gui.calibration_controller.CalibrationController`: the calibration steps;
- :class:`app.gui.run_controller.RunController`: prepare, launch, pause and abort a run;
- :class:`app.gui.views_controller.ViewsController`: the data shown, its estimates, the redraw;
- :class:`app.gui.replay_controller.ReplayController`: sessions, timeline, the Session tab.

The window says what goes on (:meth:`MainWindow.phase`, the run bar's line) from what the
controllers say, routes Abort and EMERGENCY STOP to whatever goes on, and hands a run's
documents to the views and the Instrument panel. Messages go through ``message_fn(level,
title, text)`` (default: a non-modal QMessageBox) and are kept in :attr:`MainWindow.messages`.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from pathlib import Path
from typing import Any

from PySide6.QtCore import QSettings, Qt, QTimer
from PySide6.QtWidgets import QDockWidget, QMainWindow, QMessageBox, QTabWidget

from app.documents import Document
from app.gui.calibration_controller import CalibrationController
from app.gui.gui_gc import GuiThreadCollector
from app.gui.instrument_controller import InstrumentController
from app.gui.log_panel import LogPanel
from app.gui.menus import Menus
from app.gui.plan_controller import PlanController, simulated_limits_motion
from app.gui.replay_controller import ReplayController
from app.gui.run_bar import RunBar, RunBarController
from app.gui.run_controller import RunController, default_session_dir
from app.gui.tasks import BackgroundTasks
from app.gui.views_controller import ViewsController
from app.plans import Limits, MotionParams
from app.run.live_estimate import LiveEstimator
from estimation.estimator import EstimateOptions

log = logging.getLogger("app.gui")

MessageFn = Callable[[str, str, str], None]
InstrumentFactory = Callable[[bool, str], Any]
ORGANISATION = "microbrdf"
INSTRUMENT_TAB, PLAN_TAB, VIEWS_TAB, CALIBRATION_TAB, SESSION_TAB = range(5)


def default_instrument_factory(
    simulated: bool, config_path: str, sample: str | Path | None = None
) -> Any:
    """A connected instrument from the one factory (:func:`app.run.factory.build_instrument`):
    the simulated one (with the config's tables when a path is given; ``sample``: the profile
    CSV in its beam, None: the bundled one) or the hardware of the config file."""
    from app.run.factory import build_instrument

    backend = "simulated" if simulated else "hardware"
    return build_instrument(config_path or None, backend, sample=sample, connect=True)


def default_size(screen: Any) -> tuple[int, int]:
    """The first window size: 90 % of the screen's free area, at most 1600 × 1000."""
    if screen is None:
        return 1280, 800
    g = screen.availableGeometry()
    return min(1600, int(0.9 * g.width())), min(1000, int(0.9 * g.height()))


def _fwd(ctl: str, name: str, writable: bool = False) -> property:
    """A window attribute that is a controller's (read, and written when ``writable``)."""

    def get(self: MainWindow) -> Any:
        return getattr(getattr(self, ctl), name)

    def put(self: MainWindow, value: Any) -> None:
        setattr(getattr(self, ctl), name, value)

    return property(get, put if writable else None)


class MainWindow(QMainWindow):
    """The application window; see the module docstring."""

    link = _fwd("instrument_ctl", "link")
    last_command = _fwd("instrument_ctl", "last_command", writable=True)
    run = _fwd("run_ctl", "run")
    points_seen = _fwd("run_ctl", "points_seen")
    last_stop = _fwd("run_ctl", "last_stop")
    last_session_path = _fwd("run_ctl", "last_session_path")
    next_session_path = _fwd("run_ctl", "next_session_path", writable=True)
    run_closed = _fwd("run_ctl", "run_closed")
    settings_hook = _fwd("run_ctl", "settings_hook", writable=True)
    data = _fwd("views_ctl", "data")
    mode = _fwd("views_ctl", "mode")
    redraws = _fwd("views_ctl", "redraws")
    redraw_s = _fwd("views_ctl", "redraw_s")
    source = _fwd("replay_ctl", "source")
    last_abort = _fwd("bar_ctl", "last_abort")

    def __init__(
        self,
        *,
        settings: QSettings | None = None,
        message_fn: MessageFn | None = None,
        instrument_factory: InstrumentFactory | None = None,
        session_dir: Path | None = None,
        estimate_interval_s: float = 0.5,
    ) -> None:
        super().__init__()
        # garbage cycles (Qt objects among them) collected in this thread only (app/gui/gui_gc.py)
        self._collector = GuiThreadCollector(self)
        self.setWindowTitle("microbrdf")
        self.settings = settings if settings is not None else QSettings(ORGANISATION, "gui")
        self.messages: list[tuple[str, str, str]] = []
        self._message_fn = message_fn
        self._boxes: list[QMessageBox] = []
        self.instrument_factory = instrument_factory or default_instrument_factory
        self.session_dir = session_dir
        self._closing = False

        self.tasks = BackgroundTasks(parent=self)
        #: the live estimator of every run and of a replay's timeline, in one spawned process
        self.live = LiveEstimator(
            None, options=EstimateOptions(time_budget_s=3.0, uncertainty=False), process=True
        )
        self.instrument_ctl = InstrumentController(
            self.tasks, lambda sim, cfg: self.instrument_factory(sim, cfg), parent=self
        )
        self.plan_ctl = PlanController(self.tasks, limits_motion=self._limits_motion, parent=self)
        self.calibration_ctl = CalibrationController(self.tasks, parent=self)
        self.run_ctl = RunController(self.tasks, self.live, session_dir, parent=self)
        self.views_ctl = ViewsController(self.live, estimate_interval_s, parent=self)
        self.replay_ctl = ReplayController(self.tasks, self.settings, parent=self)
        self.bar = RunBar(self)
        self.addToolBar(self.bar)
        self.bar_ctl = RunBarController(
            self.bar, self.instrument_ctl, self.calibration_ctl, self.run_ctl, self.replay_ctl, self
        )
        b = self.bar_ctl  # the run bar's buttons, as the window's methods
        self.phase, self.update_status, self.update_controls = (
            b.phase,
            b.update_status,
            b.update_controls,
        )
        self.pause_run, self.resume_run, self.toggle_pause = b.pause, b.resume, b.toggle_pause
        self.abort_run, self.emergency_stop = b.abort, b.emergency_stop
        self._build_tabs()
        self.menus = Menus(self, self.bar, self.views_ctl, self.replay_ctl, self.message,
                           lambda: Path(self.session_dir or default_session_dir()))  # fmt: skip
        self._wire()
        self.setAcceptDrops(True)
        self._restore_settings()
        self.timer = QTimer(self)
        self.timer.setInterval(66)  # ~15 Hz: the views redraw when something changed
        self.timer.timeout.connect(self._tick)
        self.timer.start()
        self.update_controls()

    # ================================================================ building
    def _build_tabs(self) -> None:
        self.instrument_panel = self.instrument_ctl.panel
        self.plan_panel = self.plan_ctl.panel
        self.calibration_panel = self.calibration_ctl.panel
        self.views, self.adaptive_panel = self.views_ctl.views, self.views_ctl.adaptive_panel
        self.views_split = self.views_ctl.split
        self.views_ctl.page_layout.insertWidget(0, self.replay_ctl.bar)
        r = self.replay_ctl
        self.session_text, self.timeline, self.play_btn = r.session_text, r.timeline, r.play_btn
        self.timeline_bar, self.timeline_label, self.play_timer = (
            r.bar,
            r.timeline_label,
            r.play_timer,
        )
        for name in ("act_start", "act_pause", "act_resume", "act_abort", "act_estop",
                     "estop_btn", "progress", "state_label"):  # fmt: skip
            setattr(self, name, getattr(self.bar, name))
        self.tabs = QTabWidget()
        for widget, title in ((self.instrument_panel, "Instrument"), (self.plan_panel, "Plan"),
                              (self.views_ctl.page, "Views"),
                              (self.calibration_panel, "Calibration"),
                              (self.session_text, "Session")):  # fmt: skip
            self.tabs.addTab(widget, title)
        self.setCentralWidget(self.tabs)
        self.log_panel = LogPanel()
        dock = self.log_dock = QDockWidget("Log", self)
        dock.setObjectName("log-dock")
        dock.setWidget(self.log_panel)
        dock.setFeatures(
            QDockWidget.DockWidgetFeature.DockWidgetMovable
            | QDockWidget.DockWidgetFeature.DockWidgetFloatable
        )
        self.addDockWidget(Qt.DockWidgetArea.BottomDockWidgetArea, dock)
        self.resizeDocks([dock], [110], Qt.Orientation.Vertical)  # the views get the height
        root = logging.getLogger()
        root.addHandler(self.log_panel.handler)
        if root.level > logging.INFO or root.level == 0:
            root.setLevel(logging.INFO)

    def _wire(self) -> None:
        ins, cal, run, rep = (
            self.instrument_ctl,
            self.calibration_ctl,
            self.run_ctl,
            self.replay_ctl,
        )
        for c in (ins, self.plan_ctl, cal, run, rep):
            c.message.connect(self.message)
        ins.changed.connect(self._instrument_changed)
        self.bar_ctl.controls.connect(self._controls)
        self.calibration_panel.step_requested.connect(self._calibrate)
        run.launched.connect(self._launched)
        run.document.connect(self._route)
        run.finished.connect(lambda stop: self._add_recent_if_exists(self.last_session_path))
        run.closed.connect(self._run_closed)
        rep.shown.connect(self.views_ctl.show_replay)
        rep.decisions.connect(self.views_ctl.show_session_decisions)
        rep.opened.connect(self._opened)
        self.tabs.currentChanged.connect(lambda i: ins.set_shown(i == INSTRUMENT_TAB))
        ins.set_shown(self.tabs.currentIndex() == INSTRUMENT_TAB)
        self.bar.act_start.triggered.connect(self.start_run)

    # ================================================================ messages, settings
    def message(self, level: str, title: str, text: str) -> None:
        """Tell the user (non-blocking); ``level``: info | warning | error."""
        self.messages.append((level, title, text))
        {"info": log.info, "warning": log.warning}.get(level, log.error)("%s: %s", title, text)
        if self._message_fn is not None:
            self._message_fn(level, title, text)
            return
        icon = {"info": QMessageBox.Icon.Information, "warning": QMessageBox.Icon.Warning}
        box = QMessageBox(icon.get(level, QMessageBox.Icon.Critical), title, text,
                          QMessageBox.StandardButton.Ok, self)  # fmt: skip
        box.setModal(False)
        box.setAttribute(Qt.WidgetAttribute.WA_DeleteOnClose)
        box.finished.connect(lambda _=0, b=box: self._boxes.remove(b) if b in self._boxes else None)
        self._boxes.append(box)
        box.show()

    def _restore_settings(self) -> None:
        geo = self.settings.value("window/geometry")
        if geo is not None:
            self.restoreGeometry(geo)
        else:
            self.resize(*default_size(self.screen()))
        self.instrument_ctl.restore(self.settings)
        self.plan_ctl.restore(self.settings)

    def save_settings(self) -> None:
        self.settings.setValue("window/geometry", self.saveGeometry())
        self.instrument_ctl.save(self.settings)
        self.plan_ctl.save(self.settings)
        self.settings.sync()

    def recent_files(self) -> list[str]:
        return self.replay_ctl.recent_files()

    def _add_recent_if_exists(self, path: Path | None) -> None:
        if path is not None and Path(path).exists():
            self.replay_ctl.add_recent(path)

    # ================================================================ actions
    def _instrument_changed(self) -> None:
        if self.calibration_ctl.link is not self.link:
            self.calibration_ctl.set_link(self.link)
        if self.link is None and not self.run_ctl.active:  # disconnected: its last run is past
            self.run_ctl.run = None

    def _controls(self, connected: bool, busy: bool) -> None:
        self.instrument_panel.set_connected(connected, self.link.name if self.link else "", busy)
        self.calibration_panel.set_enabled(connected, busy)

    def _tick(self) -> None:
        self.views_ctl.tick()
        self.bar_ctl.update_status()

    def connect_instrument(self, simulated: bool = True, config_path: str = "") -> None:
        self.bar_ctl.clear_abort()
        self.instrument_ctl.connect_instrument(simulated, config_path)

    def _limits_motion(self) -> tuple[Limits, MotionParams]:
        link = self.link
        return (link.limits(), link.motion()) if link is not None else simulated_limits_motion()

    def request_dry_run(self) -> None:
        self.plan_ctl.request_dry_run()

    def _calibrate(self, kind: str) -> None:
        if self.phase() in ("idle", "replaying"):
            self.bar_ctl.clear_abort()
            self.calibration_ctl.calibrate(kind, self.plan_ctl.quiet_plan())

    def start_run(self) -> None:
        if self.phase() not in ("idle", "replaying"):
            return
        link = self.link
        if link is None:
            self.message("warning", "No instrument", "connect an instrument first (Instrument tab)")
            return
        plan = self.plan_ctl.plan_to_start(link.limits())
        if plan is not None:
            self.bar_ctl.clear_abort()
            self.run_ctl.start(link, plan)

    def _launched(self, plan: Any, run: Any) -> None:
        self.replay_ctl.leave()
        limits = self.link.limits() if self.link is not None else None
        self.views_ctl.show_live(plan, run.engine.uid, limits)
        self.tabs.setCurrentIndex(VIEWS_TAB)

    def _route(self, doc: Document) -> None:
        """A run's document (GUI thread) to the views and the Instrument panel: stored only."""
        self.views_ctl.router(doc)
        self.instrument_ctl.status(doc)

    def _run_closed(self, path: Path | None) -> None:
        # the Session tab describes the session just closed; the Calibration tab lists the
        # records the run measured; the Instrument tab reads the devices again
        self.replay_ctl.describe(path)
        self.calibration_ctl.load_records()
        self.instrument_ctl.poll()

    # ================================================================ sessions
    def open_session(self, path: str | Path, follow: bool | None = None) -> None:
        if self.run_ctl.active or self.run_ctl.preparing is not None:
            self.message("warning", "Run in progress", "stop the run before opening a session")
            return
        self.replay_ctl.open_session(path, follow)

    def _opened(self, session: Any) -> None:
        self.bar_ctl.clear_abort()
        self.tabs.setCurrentIndex(VIEWS_TAB)

    def dragEnterEvent(self, event: Any) -> None:  # noqa: N802 - Qt API
        if event.mimeData().hasUrls():
            event.acceptProposedAction()

    def dropEvent(self, event: Any) -> None:  # noqa: N802 - Qt API
        files = [u.toLocalFile() for u in event.mimeData().urls() if u.isLocalFile()]
        if files:
            self.open_session(files[0])

    # ================================================================ closing
    def closeEvent(self, event: Any) -> None:  # noqa: N802 - Qt API
        self.shutdown()
        super().closeEvent(event)

    def shutdown(self) -> None:
        """Abort a run (lamp off, arms parked), close the instrument and join every thread."""
        if self._closing:
            return
        self._closing = True
        self.timer.stop()
        self.instrument_ctl.timer.stop()
        try:
            self.save_settings()
        except Exception as exc:
            log.warning("settings not saved: %s", exc)
        if self.calibration_ctl.hook is not None:  # a calibration step: ended, not stored
            self.calibration_ctl.hook.abort("the application is closing")
        self.run_ctl.shutdown()  # a preparation: no run starts; a run: aborted, joined
        self.replay_ctl.close()
        self.tasks.close()
        self.instrument_ctl.close()
        self.views_ctl.close()
        self.live.close()
        logging.getLogger().removeHandler(self.log_panel.handler)
        for b in list(self._boxes):
            b.close()
        self._collector.stop()
