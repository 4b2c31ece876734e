"""The main window: run bar, tabs (Instrument, Plan, Views, Calibration, Session), Log dock.

Threads: the engine runs the plan on its own thread and calls :class:`DocumentBridge`, whose
signal Qt queues into the GUI thread; the live estimator
(:class:`app.run.live_estimate.LiveEstimator`, the same as ``acquire``'s, in its own process,
results through :class:`LiveBridge`) and every blocking device call, dry run or file read
(:class:`BackgroundTasks`) run on worker threads.
The GUI thread only stores documents (cheap) and redraws on a QTimer (~15 Hz) when something
changed, so the event loop stays responsive during a run.

Messages (bad session, bad config, plan outside the limits, a device fault) go through
``message_fn(level, title, text)``; the default shows a non-modal QMessageBox, and every
message is also kept in :attr:`MainWindow.messages` (tests read it).
"""

from __future__ import annotations

import logging
import math
import os
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from PySide6.QtCore import QObject, QSettings, Qt, QTimer, Signal
from PySide6.QtGui import QAction, QKeySequence
from PySide6.QtWidgets import (
    QDockWidget,
    QFileDialog,
    QHBoxLayout,
    QLabel,
    QMainWindow,
    QMessageBox,
    QPlainTextEdit,
    QProgressBar,
    QPushButton,
    QSlider,
    QSplitter,
    QTabWidget,
    QToolBar,
    QVBoxLayout,
    QWidget,
)

from app.documents import DecisionDoc, EstimateDoc, LogDoc, PointDoc, StartDoc, StopDoc
from app.engine import DevicesBusy
from app.gui.adaptive_panel import AdaptivePanel
from app.gui.calibration_panel import CalibrationPanel
from app.gui.controller import (
    InstrumentLink,
    LiveBridge,
    RunController,
    default_session_path,
)
from app.gui.gui_gc import GuiThreadCollector
from app.gui.instrument_panel import InstrumentPanel
from app.gui.log_panel import LogPanel
from app.gui.plan_panel import PlanPanel
from app.gui.rundata import RunData, from_session
from app.gui.tasks import BackgroundTasks
from app.gui.views import LiveViews
from app.plans import Limits, MotionParams, Plan, check_plan, dry_run, format_duration
from app.run.commands import SafeResult
from app.run.live_estimate import LiveEstimator, LiveResult
from estimation.errors import InputError
from estimation.estimator import EstimateOptions

log = logging.getLogger("app.gui")

MessageFn = Callable[[str, str, str], None]
InstrumentFactory = Callable[[bool, str], Any]
MAX_RECENT = 8
ORGANISATION = "microbrdf"


def default_instrument_factory(
    simulated: bool, config_path: str, sample: str | Path | None = None
) -> Any:
    """A connected instrument from the one factory (:func:`app.run.factory.build_instrument`):
    the simulated one (with the config's tables when a path is given; ``sample``: the profile
    CSV in its beam, None: the bundled one) or the hardware of the config file."""
    from app.run.factory import build_instrument

    backend = "simulated" if simulated else "hardware"
    return build_instrument(config_path or None, backend, sample=sample, connect=True)


def default_size(screen) -> tuple[int, int]:
    """The first window size: 90 % of the screen's free area, at most 1600 × 1000 (1920 × 1080:
    1600 × 1000; a 1280 × 800 laptop: about 1150 × 700)."""
    if screen is None:
        return 1280, 800
    g = screen.availableGeometry()
    return min(1600, int(0.9 * g.width())), min(1000, int(0.9 * g.height()))


def default_session_dir() -> Path:
    env = os.environ.get("MICROBRDF_SESSION_DIR")
    if env:
        return Path(env)
    import platformdirs

    return Path(platformdirs.user_data_dir("microbrdf")) / "sessions"


class MainWindow(QMainWindow):
    """The application window; see the module docstring."""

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
        self.estimate_interval_s = estimate_interval_s
        #: applied to the run settings before each run (benchmarks pace the simulator with it)
        self.settings_hook: Callable[[Any], Any] | None = None

        self.link: InstrumentLink | None = None
        self.run: RunController | None = None
        self.data: RunData | None = None  # what the views show (live, or replay up to k)
        self.source: RunData | None = None  # the whole replayed session
        self.session = None
        self.mode = "none"  # none | live | replay
        self.tail = None
        self.points_seen = 0
        self._generation = 0
        self._estimated_at: dict[float, int] = {}
        self._last_estimate_t = 0.0
        self._poll_pending = False
        self._connecting = False
        self._starting = False
        self._calibrating = False
        self._closing = False
        self._prompter = OperatorPrompt(self)
        self._procedure = None  # the StepHook of a calibration step in progress
        self._preparing: RunController | None = None  # a run being prepared (calibration…)
        #: an Abort or EMERGENCY STOP pressed while connecting: ("abort"|"emergency", reason)
        self._stop_on_connect: tuple[str, str] | None = None
        #: what the last Abort or EMERGENCY STOP ended outside a run ('' : nothing yet)
        self.last_abort = ""
        self.last_stop: StopDoc | None = None
        #: the last device command's (title, result or exception)
        self.last_command: tuple[str, object] | None = None
        self.last_session_path: Path | None = None
        #: the session file of the next run (None: a new name in the session folder)
        self.next_session_path: Path | None = None
        #: the last run's engine thread has ended and its session file is closed
        self.run_closed = False

        self.tasks = BackgroundTasks(parent=self)
        #: the live estimator of every run (and of a replayed session's timeline), in one
        #: spawned process kept for the window's life
        self.live = LiveEstimator(
            None, options=EstimateOptions(time_budget_s=3.0, uncertainty=False), process=True
        )
        self.live_bridge = LiveBridge(self)
        self.live.on_result.append(self.live_bridge)
        self.live_bridge.result.connect(self._on_estimate)

        self._build_ui()
        self._build_actions()
        self.setAcceptDrops(True)
        self._restore_settings()

        self.redraw_timer = QTimer(self)
        self.redraw_timer.setInterval(66)  # ~15 Hz
        self.redraw_timer.timeout.connect(self._tick)
        self.redraw_timer.start()
        self.poll_timer = QTimer(self)
        self.poll_timer.setInterval(500)
        self.poll_timer.timeout.connect(self._poll)
        self.poll_timer.start()
        self.tail_timer = QTimer(self)
        self.tail_timer.setInterval(300)
        self.tail_timer.timeout.connect(self._poll_tail)
        self.play_timer = QTimer(self)
        self.play_timer.setInterval(50)
        self.play_timer.timeout.connect(self._play_step)
        self._update_controls()

    # ================================================================ UI
    def _build_ui(self) -> None:
        self.instrument_panel = InstrumentPanel()
        self.plan_panel = PlanPanel()
        self.views = LiveViews()
        self.calibration_panel = CalibrationPanel()
        self.session_text = QPlainTextEdit(readOnly=True)
        self.session_text.setPlaceholderText(
            "File → Open (Ctrl+O), drag a session file (.h5) here, or pick a recent file."
        )
        self.log_panel = LogPanel()

        # replay timeline above the views
        views_page = QWidget()
        vl = QVBoxLayout(views_page)
        vl.setContentsMargins(0, 0, 0, 0)
        self.timeline_bar = QWidget()
        tl = QHBoxLayout(self.timeline_bar)
        tl.setContentsMargins(4, 0, 4, 0)
        self.play_btn = QPushButton("▶ Play")
        self.play_btn.setCheckable(True)
        self.play_btn.toggled.connect(self._toggle_play)
        self.timeline = QSlider(Qt.Orientation.Horizontal)
        self.timeline.setMinimum(0)
        self.timeline.valueChanged.connect(self._timeline_moved)
        self.timeline_label = QLabel("—")
        tl.addWidget(QLabel("Replay timeline:"))
        tl.addWidget(self.play_btn)
        tl.addWidget(self.timeline, 1)
        tl.addWidget(self.timeline_label)
        self.timeline_bar.setVisible(False)
        vl.addWidget(self.timeline_bar)
        # an adaptive run's decisions beside the views (hidden for other plans)
        self.adaptive_panel = AdaptivePanel()
        self.adaptive_panel.setVisible(False)
        split = QSplitter(Qt.Orientation.Horizontal)
        split.addWidget(self.views)
        split.addWidget(self.adaptive_panel)
        split.setStretchFactor(0, 4)
        split.setStretchFactor(1, 1)
        split.setChildrenCollapsible(False)
        self.views_split = split
        vl.addWidget(split, 1)

        self.tabs = QTabWidget()
        self.tabs.addTab(self.instrument_panel, "Instrument")
        self.tabs.addTab(self.plan_panel, "Plan")
        self.tabs.addTab(views_page, "Views")
        self.tabs.addTab(self.calibration_panel, "Calibration")
        self.tabs.addTab(self.session_text, "Session")
        self.setCentralWidget(self.tabs)

        dock = QDockWidget("Log", self)
        dock.setObjectName("log-dock")
        dock.setWidget(self.log_panel)
        dock.setFeatures(
            QDockWidget.DockWidgetFeature.DockWidgetMovable
            | QDockWidget.DockWidgetFeature.DockWidgetFloatable
        )
        self.addDockWidget(Qt.DockWidgetArea.BottomDockWidgetArea, dock)
        self.log_dock = dock
        # a few lines of log by default: the views get the height
        self.resizeDocks([dock], [110], Qt.Orientation.Vertical)
        logging.getLogger().addHandler(self.log_panel.handler)
        if logging.getLogger().level > logging.INFO or logging.getLogger().level == 0:
            logging.getLogger().setLevel(logging.INFO)

        self.instrument_panel.connect_requested.connect(self.connect_instrument)
        self.instrument_panel.disconnect_requested.connect(self.disconnect_instrument)
        self.instrument_panel.torque_requested.connect(self._torque)
        self.instrument_panel.lamp_requested.connect(self._lamp)
        self.plan_panel.dry_run_requested.connect(self.request_dry_run)
        self.calibration_panel.step_requested.connect(self._calibrate)

    def _build_actions(self) -> None:
        bar = QToolBar("Run")
        bar.setObjectName("run-toolbar")
        bar.setMovable(False)
        self.addToolBar(bar)

        def action(text: str, key: str | QKeySequence, slot, tip: str) -> QAction:
            a = QAction(text, self)
            a.setShortcut(QKeySequence(key))
            a.setShortcutContext(Qt.ShortcutContext.WindowShortcut)
            a.setToolTip(f"{tip} ({QKeySequence(key).toString()})")
            a.triggered.connect(slot)
            self.addAction(a)
            return a

        self.act_start = action("Start", "F5", self.start_run, "start the plan")
        self.act_pause = action("Pause", "Space", self.toggle_pause, "pause / resume")
        self.act_resume = QAction("Resume", self)
        self.act_resume.triggered.connect(self.resume_run)
        self.act_abort = action("Abort", "Esc", self.abort_run, "abort: lamp off, arms parked")
        for a in (self.act_start, self.act_pause, self.act_abort):
            bar.addAction(a)
        bar.addSeparator()
        self.estop_btn = QPushButton("EMERGENCY STOP")
        self.estop_btn.setToolTip("halt motion and switch the lamp off now (Ctrl+E)")
        self.estop_btn.setStyleSheet(
            "QPushButton { background: #d00000; color: white; font-weight: bold; "
            "padding: 4px 14px; border-radius: 4px; } QPushButton:pressed { background: #800000; }"
        )
        self.estop_btn.clicked.connect(self.emergency_stop)
        bar.addWidget(self.estop_btn)
        self.act_estop = action("Emergency stop", "Ctrl+E", self.emergency_stop, "emergency stop")
        bar.addSeparator()
        self.progress = QProgressBar()
        self.progress.setMinimumWidth(260)
        self.progress.setFormat("%v / %m points")
        bar.addWidget(self.progress)
        self.state_label = QLabel("  idle")
        self.state_label.setMinimumWidth(320)
        bar.addWidget(self.state_label)

        m = self.menuBar().addMenu("&File")
        a = QAction("&Open session…", self)
        a.setShortcut(QKeySequence.StandardKey.Open)
        a.triggered.connect(self._open_dialog)
        m.addAction(a)
        self.recent_menu = m.addMenu("Open &recent")
        m.addSeparator()
        a = QAction("&Quit", self)
        a.setShortcut(QKeySequence("Ctrl+Q"))
        a.triggered.connect(self.close)
        m.addAction(a)
        r = self.menuBar().addMenu("&Run")
        for a in (self.act_start, self.act_pause, self.act_resume, self.act_abort, self.act_estop):
            r.addAction(a)
        self._rebuild_recent()

    # ================================================================ messages
    def message(self, level: str, title: str, text: str) -> None:
        """Tell the user (non-blocking); ``level``: info | warning | error."""
        self.messages.append((level, title, text))
        getattr(log, {"info": "info", "warning": "warning"}.get(level, "error"))(
            "%s: %s", title, text
        )
        if self._message_fn is not None:
            self._message_fn(level, title, text)
            return
        icon = {
            "info": QMessageBox.Icon.Information,
            "warning": QMessageBox.Icon.Warning,
        }.get(level, QMessageBox.Icon.Critical)
        box = QMessageBox(icon, title, text, QMessageBox.StandardButton.Ok, self)
        box.setModal(False)
        box.setAttribute(Qt.WidgetAttribute.WA_DeleteOnClose)
        box.finished.connect(lambda _=0, b=box: self._boxes.remove(b) if b in self._boxes else None)
        self._boxes.append(box)
        box.show()

    # ================================================================ settings
    def _restore_settings(self) -> None:
        s = self.settings
        geo = s.value("window/geometry")
        if geo is not None:
            self.restoreGeometry(geo)
        else:
            self.resize(*default_size(self.screen()))
        self.instrument_panel.config_path.setText(str(s.value("instrument/config", "")))
        if str(s.value("instrument/simulated", "true")) == "false":
            self.instrument_panel.real.setChecked(True)
        step = s.value("plan/step")
        if step is not None:
            try:
                self.plan_panel.paper_step.setValue(float(step))
            except (TypeError, ValueError):
                pass
        self.plan_panel.paper_thetas.setText(str(s.value("plan/thetas", "90")))
        self.plan_panel.toml_path.setText(str(s.value("plan/toml", "")))
        try:
            self.plan_panel.kind.setCurrentIndex(int(s.value("plan/kind", 0)))
        except (TypeError, ValueError):
            pass

    def save_settings(self) -> None:
        s = self.settings
        s.setValue("window/geometry", self.saveGeometry())
        s.setValue("instrument/config", self.instrument_panel.config_path.text())
        s.setValue(
            "instrument/simulated", "true" if self.instrument_panel.sim.isChecked() else "false"
        )
        s.setValue("plan/step", self.plan_panel.paper_step.value())
        s.setValue("plan/thetas", self.plan_panel.paper_thetas.text())
        s.setValue("plan/toml", self.plan_panel.toml_path.text())
        s.setValue("plan/kind", self.plan_panel.kind.currentIndex())
        s.sync()

    def recent_files(self) -> list[str]:
        v = self.settings.value("sessions/recent", [])
        if isinstance(v, str):
            v = [v]
        return [str(x) for x in (v or [])]

    def _add_recent(self, path: str) -> None:
        path = str(Path(path).resolve())  # a relative path means nothing once the folder changes
        files = [path] + [p for p in self.recent_files() if p != path]
        self.settings.setValue("sessions/recent", files[:MAX_RECENT])
        self._rebuild_recent()

    def _rebuild_recent(self) -> None:
        self.recent_menu.clear()
        files = self.recent_files()
        for p in files:
            a = self.recent_menu.addAction(p)
            a.triggered.connect(lambda _=False, path=p: self.open_session(path))
        self.recent_menu.setEnabled(bool(files))

    # ================================================================ instrument
    def connect_instrument(self, simulated: bool = True, config_path: str = "") -> None:
        if self.link is not None or self._connecting:
            return
        self._connecting = True
        self.last_abort = ""
        self.state_label.setText("  connecting…")
        self.instrument_panel.conn_state.setText("connecting…")
        self._update_controls()
        self.settings.setValue("instrument/config", config_path)

        def make():
            return self.instrument_factory(simulated, config_path)

        def done(inst) -> None:
            self._connecting = False
            if self._closing:
                inst.close()
                return
            self.link = InstrumentLink(inst, simulated=simulated)
            log.info("connected: %s", self.link.name)
            stop, self._stop_on_connect = self._stop_on_connect, None
            if stop is not None:  # pressed while connecting: made safe before anything else
                self._halt(stop[1], emergency=stop[0] == "emergency")
            else:
                self.state_label.setText(f"  idle: connected to {self.link.name}")
            self._update_controls()
            self._load_calibration_records()
            if stop is None:
                self._poll()

        def failed(exc: BaseException) -> None:
            self._connecting = False
            self._stop_on_connect = None
            self.state_label.setText("  idle: not connected")
            self.instrument_panel.conn_state.setText("not connected")
            where = config_path or "simulated instrument"
            title = "Config error" if isinstance(exc, InputError) else "Cannot connect"
            self.message("error", title, f"{where}: {exc}" if where not in str(exc) else str(exc))
            self._update_controls()

        self.tasks.submit(make, done, failed)

    def disconnect_instrument(self) -> None:
        if self.link is None or self.phase() in ("calibrating", "preparing", "running", "paused"):
            return
        link, self.link = self.link, None
        self.run = None
        self.tasks.submit(link.close)
        self._update_controls()

    def _poll(self) -> None:
        if (
            self.link is None
            or self._poll_pending
            or (self.run is not None and self.run.active)
            or self._starting
            or self._calibrating
            or self._closing
        ):
            return
        self._poll_pending = True
        link = self.link

        def done(st: dict) -> None:
            self._poll_pending = False
            if self.link is link:
                self.instrument_panel.show_poll(st)

        def failed(exc: BaseException) -> None:
            self._poll_pending = False
            if self.link is link and not isinstance(exc, DevicesBusy):  # busy: next time
                self.instrument_panel.show_device_error(str(exc))

        self.tasks.submit(link.poll, done, failed)

    def _device_command(self, what: str, fn: Callable[[], object]) -> None:
        """Run one of the engine's device commands in a worker; the engine serialises it with
        a run or refuses it (one line, shown as a warning), a fault is shown where it
        happened. ``last_command`` keeps the outcome (tests read it)."""
        if self.link is None:
            return

        def done(result: object) -> None:
            self.last_command = (what, result)
            if isinstance(result, SafeResult) and result.errors:
                for e in result.errors:
                    self.instrument_panel.show_device_error(e)
                self.message("error", what, "; ".join(result.errors))
            self._poll()

        def failed(exc: BaseException) -> None:
            self.last_command = (what, exc)
            if isinstance(exc, DevicesBusy):
                self.message("warning", what, str(exc))
                return
            self.instrument_panel.show_device_error(str(exc))
            self.message("error", what, str(exc))

        self.tasks.submit(fn, done, failed)

    def _torque(self, on: bool) -> None:
        link = self.link
        if link is not None:
            self._device_command("Torque", lambda: link.torque(on))

    def _lamp(self, on: bool) -> None:
        link = self.link
        if link is not None:
            self._device_command("Lamp", (lambda: link.lamp_on()) if on else link.lamp_off)

    # ================================================================ plan
    def _limits_motion(self) -> tuple[Limits, MotionParams]:
        if self.link is not None:
            return self.link.limits(), self.link.motion()
        try:
            from app.config import load_config

            cfg = load_config(Path(__file__).resolve().parents[2] / "config" / "simulated.toml")
            return cfg.limits(), cfg.motion()
        except Exception:
            return Limits(), MotionParams()

    def current_plan(self) -> Plan | None:
        """The plan panel's plan, or None after a message saying what is wrong."""
        try:
            return self.plan_panel.plan()
        except InputError as exc:
            self.plan_panel.show_error(str(exc))
            self.message("error", "Plan error", str(exc))
            return None

    def request_dry_run(self) -> None:
        plan = self.current_plan()
        if plan is None:
            return
        limits, motion = self._limits_motion()
        self.plan_panel.summary.setText("dry run…")

        def work():
            from app.plans.ordering import order_points

            check = check_plan(plan, limits)
            route = list(order_points(list(check.reachable), motion, limits).points)
            dr = dry_run(plan, limits, motion, order=[p.index for p in route])
            return dr, route

        def done(result) -> None:
            dr, route = result
            self.plan_panel.show_dry_run(plan, dr, route)

        self.tasks.submit(work, done, lambda e: self.plan_panel.show_error(str(e)))

    # ================================================================ run
    def start_run(self) -> None:
        if self._starting or self._calibrating or (self.run is not None and self.run.active):
            return
        if self.link is None:
            self.message("warning", "No instrument", "connect an instrument first (Instrument tab)")
            return
        plan = self.current_plan()
        if plan is None:
            return
        limits = self.link.limits()
        check = check_plan(plan, limits)
        if not check.reachable:
            first = "; ".join(f"#{p.index}: {r}" for p, r in check.unreachable[:3])
            self.message(
                "error",
                "Plan outside the limits",
                f"plan {plan.name}: no point is reachable ({first})",
            )
            return
        if check.unreachable:
            # one line in the log and the plan tab, with the engine's count (all unreachable
            # points, whatever the reason); no pop-up over the plots on every start
            first = "; ".join(
                f"#{p.index} (theta {p.theta_deg:g}, phi_i {p.phi_i_deg:g}, "
                f"phi_r {p.phi_r_deg:g}): {r}"
                for p, r in check.unreachable[:3]
            )
            n = len(check.unreachable)
            text = (
                f"plan {plan.name}: {n} of {check.total} points are unreachable and will not "
                f"be measured: {first}" + (f"; and {n - 3} more" if n > 3 else "")
            )
            log.warning("%s", text)
            self.plan_panel.show_warning(text)
        if self.next_session_path is not None:
            path, self.next_session_path = self.next_session_path, None
        else:
            directory = self.session_dir or default_session_dir()
            path = default_session_path(Path(directory), plan.name).resolve()
        run = RunController(self.link, self, live=self.live)
        run.bridge.document.connect(self._on_document)
        self._starting = True
        self._preparing = run
        self.last_abort = ""
        self.state_label.setText("  preparing the run (calibration, session file)…")
        self._update_controls()

        def prepare() -> RunController:
            run.prepare(
                plan, path, metadata={"operator_interface": "gui"}, settings_hook=self.settings_hook
            )
            return run

        def failed(exc: BaseException) -> None:
            self._starting = False
            self._preparing = None
            if run.hook.reason is not None:  # Abort / EMERGENCY STOP while it was prepared
                self._aborted(f"run not started: {run.hook.reason} while it was prepared")
                return
            self.message("error", "Cannot start the run", str(exc))
            self._update_controls()

        self.tasks.submit(prepare, lambda r: self._launch(r, plan, path), failed)

    def _launch(self, run: RunController, plan: Plan, path: Path) -> None:
        self._starting = False
        self._preparing = None
        if self._closing:
            run.discard()
            return
        self.run = run
        self.last_session_path = path
        self.last_stop = None
        self.run_closed = False
        self._stop_tail()
        self.mode = "live"
        self.timeline_bar.setVisible(False)
        self.source = None
        self._generation += 1
        self._estimated_at.clear()
        self.points_seen = 0
        self.data = RunData(plan.step_deg, plan.thetas_deg, len(plan))
        self.views.clear_results()
        self.views.show_data(self.data)
        self._show_adaptive(plan)
        self.tabs.setCurrentIndex(2)
        try:
            run.launch()
        except RuntimeError as exc:  # DevicesBusy: a device command did not let go in time
            run.discard()
            self.run = None
            self.message("error", "Cannot start the run", str(exc))
            self._update_controls()
            return
        log.info("run started: plan %s, session %s", plan.name, path)
        self._update_controls()

    def phase(self) -> str:
        """What the window is doing: connecting, calibrating, preparing, running, paused,
        aborting, replaying (a session playing), or idle."""
        if self._connecting:
            return "connecting"
        if self._calibrating:
            return "calibrating"
        if self._starting:
            return "preparing"
        if self.run is not None and self.run.active:
            return self.run.state()
        if self.mode == "replay" and self.play_btn.isChecked():
            return "replaying"
        return "idle"

    def _step_hook(self):
        """The hook of the calibration step or the run's preparation going on (None: none)."""
        if self._procedure is not None:
            return self._procedure
        return self._preparing.hook if self._preparing is not None else None

    def toggle_pause(self) -> None:
        hook = self._step_hook()
        if hook is not None:
            (self.resume_run if hook.paused else self.pause_run)()
            return
        if self.run is None:
            return
        if self.run.state() == "paused":
            self.resume_run()
        else:
            self.pause_run()

    def pause_run(self) -> None:
        hook = self._step_hook()
        if hook is not None:  # the step running holds at its next device command
            hook.pause()
            self._update_controls()
        if self.run is not None and self.run.active:
            self.run.pause()
            self._update_controls()

    def resume_run(self) -> None:
        hook = self._step_hook()
        if hook is not None:
            hook.resume()
            self._update_controls()
        if self.run is not None and self.run.active:
            self.run.resume()
            self._update_controls()

    def abort_run(self) -> None:
        """Abort whatever is going on: a run (lamp off, arms parked), its preparation (the
        calibration step ends, no other starts, the run does not start), a calibration step,
        a connection (the instrument made safe as soon as it answers), a replay (it stops);
        outside a run the lamp is switched off and motion halted, both read back."""
        phase = self.phase()
        log.warning("Abort (%s)", phase)
        if phase == "connecting":
            self._stop_on_connect = self._stop_on_connect or ("abort", "aborted while connecting")
            self.state_label.setText("  aborting: the instrument is made safe once connected")
            return
        if self._procedure is not None:
            self._procedure.abort("calibration aborted by the user")
        if self._preparing is not None:
            self._preparing.abort("aborted by the user")
        if self.run is not None and self.run.active:
            self.run.abort()
        elif self._procedure is None and self._preparing is None:
            reason = "abort"
            if phase == "replaying":
                self.play_btn.setChecked(False)
                reason = f"replay stopped at point {self.timeline.value()}"
            self._halt(reason, emergency=False)
        self._update_controls()

    def emergency_stop(self) -> None:
        """Halt motion and switch the lamp off now, through the engine (it stops the run,
        calibration step or preparation holding the devices first, without parking), on a
        thread of its own: never blocks the GUI, never waits behind other work."""
        log.warning("EMERGENCY STOP")
        if self._connecting:
            self._stop_on_connect = ("emergency", "emergency stop while connecting")
            self.state_label.setText("  emergency stop: the instrument is halted once connected")
            return
        if self._procedure is not None:
            self._procedure.mark("emergency stop", emergency=True)
        if self._preparing is not None:
            self._preparing.stop_preparation("emergency stop")
        in_run = self.run is not None and self.run.active and self._preparing is None
        if self.mode == "replay" and self.play_btn.isChecked():
            self.play_btn.setChecked(False)
        what = ""
        if self._preparing is not None:
            what = "run not started: "
        elif self._procedure is not None:
            what = f"{self._procedure.what}: "
        self._halt("emergency stop", emergency=True, report=not in_run, what=what)
        self._update_controls()

    def _halt(self, reason: str, *, emergency: bool, report: bool = True, what: str = "") -> None:
        """The instrument's halt (app/run/commands.py): the activity and the engine holding
        the devices stopped, motion halted, lamp off, both read back; in a thread of its own."""
        link = self.link
        if link is None:
            return
        title = "Emergency stop" if emergency else "Abort"

        def done(result: SafeResult) -> None:
            self.last_command = (title, result)
            log.warning("%s: %s", reason, result.summary())
            for e in result.errors:
                self.instrument_panel.show_device_error(e)
                self.message("error", title, e)
            if report:
                self._aborted(f"{what}{reason}: {result.summary()}")

        self.tasks.urgent(
            lambda: link.commands.halt(reason),
            done,
            lambda exc: self.message("error", title, str(exc)),
        )

    def _aborted(self, text: str) -> None:
        """Outside a run, an Abort or EMERGENCY STOP ended something: the run bar says so."""
        self.last_abort = text
        self.state_label.setText(f"  aborted: {text}")
        self._update_controls()

    # ================================================================ documents
    def _on_document(self, doc) -> None:
        """A document from the engine thread, delivered in the GUI thread: store it, no drawing."""
        if self.data is None or self.mode != "live":
            return
        if isinstance(doc, PointDoc):
            self.data.add_doc(doc)
            self.points_seen += 1
            self.views.mark_points()
            self._last_point = doc
        elif isinstance(doc, EstimateDoc):
            self.data.add_estimate_doc(doc)
            self.views.mark_dirty()
        elif isinstance(doc, DecisionDoc):
            self.adaptive_panel.add_doc(doc)  # a few rows a batch: shown at once
        elif isinstance(doc, StopDoc):
            self._run_finished(doc)
        elif isinstance(doc, StartDoc):
            self.data.planned = doc.to_do
        elif isinstance(doc, LogDoc):
            pass  # the engine logs the same line through Python logging (Log panel)

    def _show_adaptive(
        self, plan: Plan | None, table: Any = None, reachable: int | None = None
    ) -> None:
        """The adaptive panel for ``plan`` (hidden when it is not adaptive); ``table``: a
        session's decisions to show; ``reachable``: the candidate points (None: the plan's
        reachable ones on the connected instrument)."""
        settings = getattr(plan, "adaptive", None) if plan is not None else None
        if settings is None and table is None:
            self.adaptive_panel.setVisible(False)
            return
        target = settings.target if settings is not None else math.nan
        if reachable is None:
            limits = self.link.limits() if self.link is not None else Limits()
            reachable = len(check_plan(plan, limits).reachable) if plan is not None else 0
        n = int(reachable)
        if table is not None:
            self.adaptive_panel.show_table(table, target, n)
        else:
            self.adaptive_panel.reset(target, n)
        self.adaptive_panel.setVisible(True)

    def _run_finished(self, stop: StopDoc) -> None:
        self.last_stop = stop
        run = self.run
        text = f"run {stop.exit_status}: {stop.points} points"
        if stop.reason:
            text += f" ({stop.reason})"
        log.info("%s; session %s", text, self.last_session_path)
        if stop.exit_status == "failed":
            self.instrument_panel.show_device_error(stop.reason)
            self.message(
                "error",
                "Run stopped safely",
                f"{stop.reason} — lamp off, motion halted; {stop.points} points stored in "
                f"{self.last_session_path}",
            )
        if self.last_session_path is not None and self.last_session_path.exists():
            self._add_recent(str(self.last_session_path))
        if run is not None:
            self.tasks.submit(lambda: (run.wait(30.0), run.finished()), lambda _: self._after_run())
        self._update_controls()

    def _after_run(self) -> None:
        self.run_closed = True
        self._update_controls()
        # the session just closed goes to the Session tab, the records the run measured and
        # saved (calibration before a simulated run) to the Calibration tab
        path = self.last_session_path
        if path is not None and path.exists():
            from app.session import read_session

            self.tasks.submit(
                lambda: read_session(path),
                lambda s: self.session_text.setPlainText(describe_session(s)),
                lambda e: log.warning("session %s: %s", path, e),
            )
        self._load_calibration_records()
        self._poll()

    # ================================================================ estimates
    def _request_estimates(self) -> None:
        """Browsing a session: estimate the shown data when it changed (the live estimator
        estimates a run by itself, from the stream)."""
        data = self.data
        if data is None or self.mode != "replay" or not self.live.idle:
            return
        now = time.monotonic()
        if now - self._last_estimate_t < self.estimate_interval_s:
            return
        if self._estimated_at.get(self._generation) == len(data):
            return
        self._estimated_at[self._generation] = len(data)
        self._last_estimate_t = now
        whole = self.source is not None and len(data) == len(self.source)
        self.live.estimate_now(data.vgrid, len(data), key=self._generation, final=whole)

    def _on_estimate(self, res: LiveResult) -> None:
        """A live estimator result (GUI thread): shown if made for the data shown now."""
        run = self.run
        if self.mode == "live":
            if run is None or run.engine is None or res.key != run.engine.uid:
                return
        elif res.key != self._generation:
            return
        self.views.set_result(res)

    # ================================================================ the tick
    redraws = 0
    redraw_s = 0.0
    _shown_state: str | None = None

    def _tick(self) -> None:
        self._request_estimates()
        busy = not self.live.idle
        if busy != self.views.estimating:
            self.views.estimating = busy
            self.views.mark_dirty()
        t0 = time.perf_counter()
        if self.views.redraw():
            self.redraws += 1
            self.redraw_s += time.perf_counter() - t0
        self._update_progress()

    def _update_progress(self) -> None:
        """The run bar: the state of what is going on (the phase), never a stale one."""
        phase = self.phase()
        if phase != self._shown_state:
            self._shown_state = phase
            self._update_controls()
        run = self.run
        if phase == "connecting":
            return  # its label is set when it starts (and by an Abort pressed in it)
        if phase in ("calibrating", "preparing"):
            hook = self._step_hook()
            what = hook.what if hook is not None else "calibration"
            if phase == "preparing" and hook is not None and not (hook.reason or hook.paused):
                self.state_label.setText("  preparing the run (calibration, session file)…")
                return
            state = "stopping" if hook is not None and hook.reason else (
                "paused" if hook is not None and hook.paused else "calibrating"
            )  # fmt: skip
            self.state_label.setText(f"  {state}: {what}")
            return
        live_run = run is not None and run.engine is not None and self.mode == "live"
        if not live_run or not run.active:
            if self.last_abort:
                self.state_label.setText(f"  aborted: {self.last_abort}")
                return
            if self.mode == "replay" and self.source is not None:
                state = "replaying" if phase == "replaying" else "replay"
                self.state_label.setText(
                    f"  {state}: {self.timeline.value()} of {len(self.source)} points"
                )
                return
            if not live_run:
                return
        p = run.progress()
        self.progress.setMaximum(max(p.total, 1))
        self.progress.setValue(p.done)
        eta = format_duration(p.eta_s) if p.state in ("running", "paused") else "—"
        self.state_label.setText(
            f"  {p.state}: {p.done}/{p.total}, elapsed {format_duration(p.elapsed_s)}, ETA {eta}"
        )

    def _update_controls(self) -> None:
        connected = self.link is not None
        phase = self.phase()
        state = self.run.state() if self.run is not None else "idle"
        busy = phase in ("connecting", "calibrating", "preparing", "running", "paused", "aborting")
        stoppable = busy and phase != "aborting"
        self.act_start.setEnabled(connected and not busy)
        hook = self._step_hook()
        paused = state == "paused" or (hook is not None and hook.paused)
        self.act_pause.setEnabled(phase in ("running", "paused", "calibrating", "preparing"))
        self.act_resume.setEnabled(paused)
        # Abort stops whatever goes on, and outside a run makes a connected instrument safe
        self.act_abort.setEnabled(stoppable or phase == "replaying" or connected)
        self.estop_btn.setEnabled(connected or self._connecting)
        self.act_estop.setEnabled(connected or self._connecting)
        self.instrument_panel.set_connected(connected, self.link.name if self.link else "", busy)
        self.calibration_panel.set_enabled(connected, busy)
        self.act_pause.setText("Resume" if paused else "Pause")

    # ================================================================ sessions
    def _open_dialog(self) -> None:
        path, _ = QFileDialog.getOpenFileName(self, "Open session", "", "Sessions (*.h5 *.hdf5)")
        if path:
            self.open_session(path)

    def dragEnterEvent(self, event) -> None:  # noqa: N802 - Qt API
        if event.mimeData().hasUrls():
            event.acceptProposedAction()

    def dropEvent(self, event) -> None:  # noqa: N802 - Qt API
        for url in event.mimeData().urls():
            if url.isLocalFile():
                self.open_session(url.toLocalFile())
                break

    def open_session(self, path: str | Path, follow: bool | None = None) -> None:
        """Read a session (in a worker) and replay it; one still being written is followed
        (SessionTail) when ``follow`` is None or True."""
        if self.run is not None and self.run.active:
            self.message("warning", "Run in progress", "stop the run before opening a session")
            return
        path = str(path)
        from app.session import read_session

        def done(session) -> None:
            self._show_session(session, follow)

        def failed(exc: BaseException) -> None:
            text = str(exc) if isinstance(exc, InputError) else f"{path}: {exc}"
            self.message("error", "Cannot open session", text)

        self.tasks.submit(lambda: read_session(path), done, failed)

    def _show_session(self, session, follow: bool | None) -> None:
        self._stop_tail()
        self.last_abort = ""
        self.session = session
        self.source = from_session(session)
        self.mode = "replay"
        self._generation += 1
        self._estimated_at.clear()
        self.views.clear_results()
        self._add_recent(session.path)
        self.timeline_bar.setVisible(True)
        self.timeline.blockSignals(True)
        self.timeline.setMaximum(len(self.source))
        self.timeline.setValue(len(self.source))
        self.timeline.blockSignals(False)
        self._set_shown(len(self.source))
        self.session_text.setPlainText(describe_session(session))
        self._show_session_decisions(session)
        live = not session.closed
        if live and follow is not False:
            from app.session import SessionTail

            try:
                self.tail = SessionTail(session.path)
                self.tail.poll()  # skip what read_session already gave
                self.tail.poll_decisions()
                self.tail_timer.start()
                log.info("following %s while it is written", session.path)
            except InputError as exc:
                self.message("warning", "Cannot follow session", str(exc))
        self.tabs.setCurrentIndex(2)
        log.info("opened %s: %d points", session.path, len(self.source))

    def _show_session_decisions(self, session) -> None:
        """A session's adaptive decisions in the adaptive panel (hidden for other plans)."""
        table = getattr(session, "decisions", None)
        if table is None or not len(table):
            self.adaptive_panel.setVisible(False)
            return
        plan = None
        try:
            from app.plans.loader import parse_plan

            plan = parse_plan(session.plan_toml, str(session.path))
        except Exception:  # an unreadable stored plan: the decisions alone
            plan = None
        planned = getattr(session, "planned", {}) or {}
        reach = planned.get("reachable")
        self._show_adaptive(plan, table, int(reach.sum()) if reach is not None else 0)

    def _stop_tail(self) -> None:
        self.tail_timer.stop()
        if self.tail is not None:
            try:
                self.tail.close()
            except Exception:
                pass
            self.tail = None

    def _poll_tail(self) -> None:
        if self.tail is None or self.source is None:
            return
        try:
            pts = self.tail.poll()
            decisions = self.tail.poll_decisions()
        except Exception as exc:
            self.message("warning", "Session follow stopped", f"{self.tail.path}: {exc}")
            self._stop_tail()
            return
        if decisions is not None and self.session is not None:
            # the whole table again: a batch written across two polls is then one batch
            self.session.decisions = decisions
            self._show_session_decisions(self.session)
        if len(pts) == 0:
            return
        at_end = self.timeline.value() == self.timeline.maximum()
        self.source.add_session_points(pts)
        self.timeline.blockSignals(True)
        self.timeline.setMaximum(len(self.source))
        if at_end:
            self.timeline.setValue(len(self.source))
        self.timeline.blockSignals(False)
        if at_end:
            self._set_shown(len(self.source))

    def _timeline_moved(self, value: int) -> None:
        if self.mode == "replay" and self.source is not None:
            self._set_shown(value)

    def _set_shown(self, n: int) -> None:
        """Show the session as it was after its first ``n`` points."""
        self.data = self.source.upto(n) if n < len(self.source) else self.source
        self._generation += 1
        self._estimated_at.clear()
        self.views.clear_results()
        self.views.show_data(self.data)
        rows = self.source.rows
        when = ""
        if self.session is not None and n > 0 and len(self.session.points) >= n:
            t = float(self.session.points["time"][n - 1])
            when = time.strftime(" — %Y-%m-%d %H:%M:%S", time.localtime(t)) if t > 0 else ""
        self.timeline_label.setText(f"point {n} of {len(rows)}{when}")

    def _toggle_play(self, on: bool) -> None:
        if on:
            self.last_abort = ""
            if self.timeline.value() >= self.timeline.maximum():
                self.timeline.setValue(0)
            self.play_btn.setText("❚❚ Pause")
            self.play_timer.start()
        else:
            self.play_btn.setText("▶ Play")
            self.play_timer.stop()

    def _play_step(self) -> None:
        step = max(1, self.timeline.maximum() // 100)
        v = min(self.timeline.value() + step, self.timeline.maximum())
        self.timeline.setValue(v)
        if v >= self.timeline.maximum():
            self.play_btn.setChecked(False)

    # ================================================================ calibration
    def _load_calibration_records(self) -> None:
        name = self.link.name if self.link is not None else None

        def work():
            from app.run.calibrations import stored_records

            return stored_records(name)

        self.tasks.submit(
            work,
            self.calibration_panel.show_records,
            lambda e: log.warning("calibration records: %s", e),
        )

    def _calibrate(self, kind: str) -> None:
        """One calibration step in a worker (calibration.procedures run by the engine, with a
        :class:`app.run.procedure.StepHook` the run bar's Pause / Abort / EMERGENCY STOP act
        on), saved to the store."""
        link = self.link
        if link is None or self.phase() not in ("idle", "replaying"):
            return
        from app.run.procedure import StepHook

        hook = StepHook(f"calibration {kind}")
        self._procedure = hook
        self._calibrating = True
        self.last_abort = ""
        self._update_controls()  # the run bar: Abort on, Start off, for the whole step
        inst = link.instrument
        prompt = None if link.simulated else self._prompter.ask
        try:  # at the acceptance of the plan chosen: the run that follows reuses the record
            plan = self.plan_panel.plan()
        except InputError:
            plan = None

        def work():
            from app.run.calibrations import calibrate

            if plan is not None:
                inst.prepare_for(plan)
            # the one calibration service (as `microbrdf calibrate` and a run's preparation):
            # the stored dark and mirror zero reused, each step run by the engine under the
            # hook the run bar's Pause / Abort / EMERGENCY STOP act on
            with hook.active(inst):
                cal = calibrate(
                    inst, measure=[kind], params={"prompt": prompt}, hook=hook, say=log.info,
                    unattended=False,
                )  # fmt: skip
            return cal.records[kind], cal.paths[kind]

        def done(result) -> None:
            rec, path = result
            self._calibrating = False
            self._procedure = None
            self.calibration_panel.show_record(kind, rec)
            log.info("calibration %s saved to %s", kind, path)
            self._update_controls()
            self._load_calibration_records()

        def failed(exc: BaseException) -> None:
            self._calibrating = False
            self._procedure = None
            self.calibration_panel.show_failure(kind, str(exc))
            if hook.reason is not None:  # Abort / EMERGENCY STOP: said on the run bar
                self._aborted(f"calibration {kind}: {hook.reason}")
            else:
                self.message("error", f"Calibration: {kind}", str(exc))
            self._update_controls()

        self.tasks.submit(work, done, failed)

    # ================================================================ closing
    def closeEvent(self, event) -> None:  # noqa: N802 - Qt API
        self.shutdown()
        super().closeEvent(event)

    def shutdown(self) -> None:
        """Abort a run (lamp off, arms parked), close the instrument and join every thread."""
        if self._closing:
            return
        self._closing = True
        for t in (self.redraw_timer, self.poll_timer, self.tail_timer, self.play_timer):
            t.stop()
        try:
            self.save_settings()
        except Exception as exc:
            log.warning("settings not saved: %s", exc)
        if self._procedure is not None:  # a calibration step: ended (lamp off), not stored
            self._procedure.abort("the application is closing")
        if self._preparing is not None:  # a run's preparation: no run starts
            self._preparing.abort("the application is closing")
        if self.run is not None:
            if self.run.active:
                self.run.abort("the application is closing")
            self.run.wait(30.0)
        self.tasks.close()
        if self.link is not None:
            self.link.close()
            self.link = None
        self.live.close()
        self._stop_tail()
        logging.getLogger().removeHandler(self.log_panel.handler)
        for b in list(self._boxes):
            b.close()
        self._collector.stop()


class OperatorPrompt(QObject):
    """A calibration step asks the operator (place the standard, the mirror …) from its worker
    thread: :meth:`ask` shows a message box in the GUI thread and waits until it is closed."""

    _show = Signal(str, object)

    def __init__(self, parent: QObject | None = None) -> None:
        super().__init__(parent)
        self._show.connect(self._on_show)

    def ask(self, text: str) -> None:
        done = threading.Event()
        self._show.emit(text, done)
        done.wait()

    def _on_show(self, text: str, done: threading.Event) -> None:
        box = QMessageBox(QMessageBox.Icon.Information, "Calibration", text)
        box.setModal(False)
        box.finished.connect(lambda _=0: done.set())
        box.destroyed.connect(lambda _=None: done.set())
        box.setAttribute(Qt.WidgetAttribute.WA_DeleteOnClose)
        box.show()


def describe_session(s) -> str:
    """A text summary of a :class:`app.session.Session` for the Session tab."""
    lines = [
        f"file: {s.path}",
        f"format version: {s.format_version}; written by {s.program_name} {s.program_version}",
        f"plan: {s.plan_name} ({s.planned_count} points planned, step {s.step_deg:g} deg, "
        f"planes {', '.join(f'{t:g}' for t in s.thetas_deg)})",
        f"started: {s.start_time}; ended: {s.end_time or '—'}",
        f"status: {s.exit_status}" + (f" — {s.exit_reason}" if s.exit_reason else ""),
        f"points stored: {len(s.points)}; estimates stored: {len(s.estimates)}",
        f"calibration: {', '.join(s.calibration) or 'none'}",
    ]
    if s.sample:
        lines.append("sample: " + ", ".join(f"{k}={v}" for k, v in s.sample.items()))
    if s.metadata:
        lines.append("metadata: " + ", ".join(f"{k}={v}" for k, v in s.metadata.items()))
    if s.notes:
        lines.append("problems met while reading: " + "; ".join(s.notes))
    lines.append("")
    lines.append("log:")
    for t, level, msg in s.log[-200:]:
        stamp = time.strftime("%H:%M:%S", time.localtime(t)) if math.isfinite(t) else "?"
        lines.append(f"  {stamp} {level:7s} {msg}")
    return "\n".join(lines)
