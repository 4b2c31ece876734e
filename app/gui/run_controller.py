"""The run's controller: prepare and launch a run with the run service, pause, resume, abort,
and the run's documents handed on in the GUI thread.

A run is an :class:`app.gui.link.LiveRun` (the run service's :func:`app.run.service.prepare_run`,
as ``microbrdf acquire``): prepared in a worker (its calibration, its session file) under a
:class:`app.run.procedure.StepHook` that Pause, Abort and EMERGENCY STOP act on, then launched.
The engine's documents reach the GUI thread through the run's :class:`DocumentBridge`; this
controller counts them (:class:`RunEvents`, a :class:`app.documents.DocumentRouter`) and
re-emits each as :attr:`RunController.document` for the views and the Instrument panel.
"""

from __future__ import annotations

import logging
import os
import weakref
from collections.abc import Callable
from pathlib import Path
from typing import Any

from PySide6.QtCore import QObject, Signal

from app.documents import Document, DocumentRouter, PointDoc, StopDoc
from app.gui.link import InstrumentLink, LiveRun, default_session_path
from app.gui.tasks import BackgroundTasks
from app.plans import Plan, format_duration

log = logging.getLogger("app.gui")


def default_session_dir() -> Path:
    """``$MICROBRDF_SESSION_DIR``, else ``platformdirs.user_data_dir("microbrdf")/sessions``."""
    env = os.environ.get("MICROBRDF_SESSION_DIR")
    if env:
        return Path(env)
    import platformdirs

    return Path(platformdirs.user_data_dir("microbrdf")) / "sessions"


class RunEvents(DocumentRouter):
    """The run controller's own view of the stream: points counted, the stop handled."""

    def __init__(self, ctl: RunController) -> None:
        # a weak reference: no cycle, so the controller is freed by reference counting in the
        # thread that drops it (the GUI's), never by the cyclic collector in another thread
        self.ctl = weakref.proxy(ctl)

    def point(self, doc: PointDoc) -> None:
        self.ctl.points_seen += 1

    def stop(self, doc: StopDoc) -> None:
        self.ctl._finished(doc)


class RunController(QObject):
    """One run at a time; see the module docstring. ``live``: the live estimator every run
    subscribes (the window's, kept warm run after run)."""

    document = Signal(object)  # every document of the running run, in the GUI thread
    changed = Signal()  # preparing, launched, ended
    message = Signal(str, str, str)  # level, title, text
    aborted = Signal(str)  # a preparation ended by Abort / EMERGENCY STOP: the run bar's text
    launched = Signal(object, object)  # the plan, the LiveRun: the views start afresh
    finished = Signal(object)  # the stop document
    closed = Signal(object)  # the session path, once the engine thread ended and it is closed

    def __init__(
        self,
        tasks: BackgroundTasks,
        live: Any = None,
        session_dir: Path | None = None,
        parent: QObject | None = None,
    ) -> None:
        super().__init__(parent)
        self.tasks = tasks
        self.live = live
        self.session_dir = session_dir
        self.run: LiveRun | None = None  # the launched run (it stays after its end)
        self.preparing: LiveRun | None = None
        self.last_stop: StopDoc | None = None
        self.last_session_path: Path | None = None
        #: the session file of the next run (None: a new name in the session folder)
        self.next_session_path: Path | None = None
        #: the last run's engine thread has ended and its session file is closed
        self.run_closed = False
        self.points_seen = 0
        #: applied to the run settings before each run (benchmarks pace the simulator with it)
        self.settings_hook: Callable[[Any], Any] | None = None
        self.closing = False
        self.events = RunEvents(self)

    # ------------------------------------------------------------ state
    @property
    def active(self) -> bool:
        return self.run is not None and self.run.active

    def phase(self) -> str | None:
        """preparing, running, paused, aborting; None when no run goes on."""
        if self.preparing is not None:
            return "preparing"
        return self.run.state() if self.active else None

    def hook(self) -> Any:
        """The StepHook of the run's preparation going on (None: none)."""
        return self.preparing.hook if self.preparing is not None else None

    def paused(self) -> bool:
        h = self.hook()
        return (h is not None and h.paused) or (self.active and self.run.state() == "paused")

    def status_text(self, *, active_only: bool = True) -> str:
        """The run bar: a preparation or a run going on; with ``active_only`` False also the
        last run's end ("aborted: 369/561, elapsed …"); '' when there is nothing to say."""
        h = self.hook()
        if h is not None:
            if not (h.reason or h.paused):
                return "preparing the run (calibration, session file)…"
            return f"{'stopping' if h.reason else 'paused'}: {h.what}"
        if self.run is None or self.run.engine is None or (active_only and not self.active):
            return ""
        p = self.run.progress()
        eta = format_duration(p.eta_s) if p.state in ("running", "paused") else "—"
        return f"{p.state}: {p.done}/{p.total}, elapsed {format_duration(p.elapsed_s)}, ETA {eta}"

    # ------------------------------------------------------------ start
    def start(self, link: InstrumentLink, plan: Plan) -> bool:
        """Prepare ``plan`` on ``link`` in a worker, then launch it; False when a run is being
        prepared or going on."""
        if self.preparing is not None or self.active:
            return False
        if self.next_session_path is not None:
            path, self.next_session_path = self.next_session_path, None
        else:
            directory = Path(self.session_dir or default_session_dir())
            path = default_session_path(directory, plan.name).resolve()
        run = LiveRun(link, self, live=self.live)
        run.bridge.document.connect(self._on_document)
        self.preparing = run
        self.changed.emit()
        meta = {"operator_interface": "gui"}

        def prepare() -> LiveRun:
            run.prepare(plan, path, metadata=meta, settings_hook=self.settings_hook)
            return run

        def failed(exc: BaseException) -> None:
            self.preparing = None
            if run.hook.reason is not None:  # Abort / EMERGENCY STOP while it was prepared
                self.aborted.emit(f"run not started: {run.hook.reason} while it was prepared")
            else:
                self.message.emit("error", "Cannot start the run", str(exc))
            self.changed.emit()

        self.tasks.submit(prepare, lambda r: self._launch(r, plan, path), failed)
        return True

    def _launch(self, run: LiveRun, plan: Plan, path: Path) -> None:
        self.preparing = None
        if self.closing:
            run.discard()
            return
        self.run = run
        self.last_session_path = path
        self.last_stop = None
        self.run_closed = False
        self.points_seen = 0
        self.launched.emit(plan, run)
        try:
            run.launch()
        except RuntimeError as exc:  # DevicesBusy: a device command did not let go in time
            run.discard()
            self.run = None
            self.message.emit("error", "Cannot start the run", str(exc))
            self.changed.emit()
            return
        log.info("run started: plan %s, session %s", plan.name, path)
        self.changed.emit()

    # ------------------------------------------------------------ documents
    def _on_document(self, doc: Document) -> None:
        """A document from the engine thread, delivered in the GUI thread (no drawing)."""
        self.events(doc)
        self.document.emit(doc)

    def _finished(self, stop: StopDoc) -> None:
        self.last_stop = stop
        run = self.run
        text = f"run {stop.exit_status}: {stop.points} points"
        if stop.reason:
            text += f" ({stop.reason})"
        log.info("%s; session %s", text, self.last_session_path)
        if stop.exit_status == "failed":
            self.message.emit(
                "error",
                "Run stopped safely",
                f"{stop.reason} — lamp off, motion halted; {stop.points} points stored in "
                f"{self.last_session_path}",
            )
        self.finished.emit(stop)
        if run is not None:
            self.tasks.submit(lambda: (run.wait(30.0), run.finished()), lambda _: self._closed())
        self.changed.emit()

    def _closed(self) -> None:
        self.run_closed = True
        self.changed.emit()
        self.closed.emit(self.last_session_path)

    # ------------------------------------------------------------ pause, resume, stop
    def pause(self) -> None:
        h = self.hook()
        if h is not None:  # the step running holds at its next device command
            h.pause()
        if self.active:
            self.run.pause()
        self.changed.emit()

    def resume(self) -> None:
        h = self.hook()
        if h is not None:
            h.resume()
        if self.active:
            self.run.resume()
        self.changed.emit()

    def abort(self, reason: str = "aborted by the user") -> bool:
        """Abort the run (lamp off, arms parked) or its preparation (the step running ends,
        no other starts, the run does not start); False when neither goes on."""
        did = False
        if self.preparing is not None:
            self.preparing.abort(reason)
            did = True
        if self.active:
            self.run.abort(reason)
            did = True
        return did

    def emergency(self) -> None:
        """The emergency stop's flags on a preparation, at once (the halt command does the
        device I/O and stops the engine holding the devices)."""
        if self.preparing is not None:
            self.preparing.stop_preparation("emergency stop")

    def shutdown(self) -> None:
        """The application closes: a preparation or a run aborted, the run's thread joined."""
        self.closing = True
        if self.preparing is not None:
            self.preparing.abort("the application is closing")
        if self.run is not None:
            if self.run.active:
                self.run.abort("the application is closing")
            self.run.wait(30.0)
