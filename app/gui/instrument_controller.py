"""The Instrument tab's controller: connect, the device status, the torque and lamp commands, the
halt (Abort / EMERGENCY STOP outside a run).

Devices are reached only through the engine (:class:`app.gui.link.InstrumentLink`, the engine's
device commands of :mod:`app.run.commands`). The status the panel shows comes from

- the documents of the run that holds the devices (:class:`InstrumentStatus`, a
  :class:`app.documents.DocumentRouter`: measured angles, lamp output, the reading), and
- while nothing holds them, one status command at a time: on connecting, after each command
  and run, on Refresh, and otherwise every :data:`POLL_SHOWN_MS` while the tab is shown
  (:data:`POLL_HIDDEN_MS` behind another tab, so an idle servo fault is still seen).

Every blocking call runs on :class:`app.gui.tasks.BackgroundTasks`; results come back in the
GUI thread.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Any

from PySide6.QtCore import QObject, QTimer, Signal

from app.documents import DocumentRouter, PointDoc, StopDoc
from app.engine import DevicesBusy
from app.gui.instrument_panel import InstrumentPanel
from app.gui.link import InstrumentLink
from app.gui.tasks import BackgroundTasks
from app.run.commands import SafeResult
from estimation.errors import InputError

log = logging.getLogger("app.gui")

#: status command period while the Instrument tab is shown / hidden (ms)
POLL_SHOWN_MS = 3000
POLL_HIDDEN_MS = 15000

Factory = Callable[[bool, str], Any]


class InstrumentStatus(DocumentRouter):
    """The Instrument panel fed by a run's documents (no device call)."""

    def __init__(self, panel: InstrumentPanel) -> None:
        self.panel = panel

    def point(self, doc: PointDoc) -> None:
        self.panel.show_point(doc)

    def stop(self, doc: StopDoc) -> None:
        if doc.exit_status == "failed":
            self.panel.show_device_error(doc.reason)


class InstrumentController(QObject):
    """One instrument link at a time; see the module docstring.

    ``devices_busy``: True while a run, its preparation or a calibration step holds the
    devices (no status command is sent then: the documents say it)."""

    changed = Signal()  # connected, disconnected, connecting
    message = Signal(str, str, str)  # level, title, text
    halted = Signal(str)  # what an Abort / EMERGENCY STOP outside a run ended

    def __init__(
        self,
        tasks: BackgroundTasks,
        factory: Factory,
        panel: InstrumentPanel | None = None,
        parent: QObject | None = None,
    ) -> None:
        super().__init__(parent)
        self.tasks = tasks
        self.factory = factory
        self.panel = panel if panel is not None else InstrumentPanel()
        self.link: InstrumentLink | None = None
        self.connecting = False
        self.closing = False
        self.devices_busy: Callable[[], bool] = lambda: False
        #: an Abort or EMERGENCY STOP pressed while connecting: ("abort"|"emergency", reason)
        self.stop_on_connect: tuple[str, str] | None = None
        #: the last device command's (title, result or exception)
        self.last_command: tuple[str, object] | None = None
        self.polls = 0  # status commands sent (tests read it)
        self._poll_pending = False
        self._text = ""
        self.status = InstrumentStatus(self.panel)
        self.timer = QTimer(self)
        self.timer.setInterval(POLL_HIDDEN_MS)
        self.timer.timeout.connect(self.poll)
        self.timer.start()
        p = self.panel
        p.connect_requested.connect(self.connect_instrument)
        p.disconnect_requested.connect(self.disconnect)
        p.torque_requested.connect(self.torque)
        p.lamp_requested.connect(self.lamp)
        p.refresh_requested.connect(self.poll)

    # ------------------------------------------------------------ state
    def phase(self) -> str | None:
        return "connecting" if self.connecting else None

    def status_text(self) -> str:
        """The run bar while connecting; '' otherwise."""
        return self._text if self.connecting else ""

    def idle_text(self) -> str:
        return f"idle: connected to {self.link.name}" if self.link else "idle: not connected"

    def set_shown(self, shown: bool) -> None:
        """The Instrument tab became visible (a status now, then the faster rate) or hidden."""
        self.timer.setInterval(POLL_SHOWN_MS if shown else POLL_HIDDEN_MS)
        if shown:
            self.poll()

    # ------------------------------------------------------------ connection
    def connect_instrument(self, simulated: bool = True, config_path: str = "") -> None:
        if self.link is not None or self.connecting:
            return
        self.connecting = True
        self._text = "connecting…"
        self.panel.conn_state.setText("connecting…")
        self.changed.emit()

        def done(inst: Any) -> None:
            self.connecting = False
            if self.closing:
                inst.close()
                return
            self.link = InstrumentLink(inst, simulated=simulated)
            log.info("connected: %s", self.link.name)
            stop, self.stop_on_connect = self.stop_on_connect, None
            if stop is not None:  # pressed while connecting: made safe before anything else
                self.halt(stop[1], emergency=stop[0] == "emergency")
            self.changed.emit()
            if stop is None:
                self.poll()

        def failed(exc: BaseException) -> None:
            self.connecting = False
            self.stop_on_connect = None
            self.panel.conn_state.setText("not connected")
            where = config_path or "simulated instrument"
            title = "Config error" if isinstance(exc, InputError) else "Cannot connect"
            self.message.emit(
                "error", title, f"{where}: {exc}" if where not in str(exc) else str(exc)
            )
            self.changed.emit()

        self.tasks.submit(lambda: self.factory(simulated, config_path), done, failed)

    def stop_when_connected(self, kind: str, reason: str, text: str) -> None:
        """Abort ("abort") or EMERGENCY STOP ("emergency") pressed while connecting: the
        instrument is halted the moment it answers."""
        if kind == "emergency" or self.stop_on_connect is None:
            self.stop_on_connect = (kind, reason)
        self._text = text

    def disconnect(self) -> None:
        if self.link is None or self.devices_busy():
            return
        link, self.link = self.link, None
        self.tasks.submit(link.close)
        self.changed.emit()

    def close(self) -> None:
        self.closing = True
        self.timer.stop()
        if self.link is not None:
            self.link.close()
            self.link = None

    # ------------------------------------------------------------ status and commands
    def poll(self) -> None:
        """One status command (the engine's), unless one is pending or the devices are held."""
        link = self.link
        if link is None or self._poll_pending or self.closing or self.devices_busy():
            return
        self._poll_pending = True
        self.polls += 1

        def done(st: dict) -> None:
            self._poll_pending = False
            if self.link is link:
                self.panel.show_poll(st)

        def failed(exc: BaseException) -> None:
            self._poll_pending = False
            if self.link is link and not isinstance(exc, DevicesBusy):  # busy: next time
                self.panel.show_device_error(str(exc))

        self.tasks.submit(link.poll, done, failed)

    def command(self, what: str, fn: Callable[[], object]) -> None:
        """Run one of the engine's device commands in a worker; the engine serialises it with
        a run or refuses it (one line, shown as a warning), a fault is shown where it
        happened. ``last_command`` keeps the outcome."""

        def done(result: object) -> None:
            self.last_command = (what, result)
            if isinstance(result, SafeResult) and result.errors:
                for e in result.errors:
                    self.panel.show_device_error(e)
                self.message.emit("error", what, "; ".join(result.errors))
            self.poll()

        def failed(exc: BaseException) -> None:
            self.last_command = (what, exc)
            if isinstance(exc, DevicesBusy):
                self.message.emit("warning", what, str(exc))
                return
            self.panel.show_device_error(str(exc))
            self.message.emit("error", what, str(exc))

        self.tasks.submit(fn, done, failed)

    def torque(self, on: bool) -> None:
        link = self.link
        if link is not None:
            self.command("Torque", lambda: link.torque(on))

    def lamp(self, on: bool) -> None:
        link = self.link
        if link is not None:
            self.command("Lamp", (lambda: link.lamp_on()) if on else link.lamp_off)

    def halt(self, reason: str, *, emergency: bool, report: bool = True, what: str = "") -> None:
        """The instrument's halt (app/run/commands.py): the activity and the engine holding
        the devices stopped, motion halted, lamp off, both read back; on a thread of its own.
        ``report``: say on the run bar (:attr:`halted`) what it ended."""
        link = self.link
        if link is None:
            return
        title = "Emergency stop" if emergency else "Abort"

        def done(result: SafeResult) -> None:
            self.last_command = (title, result)
            log.warning("%s: %s", reason, result.summary())
            for e in result.errors:
                self.panel.show_device_error(e)
                self.message.emit("error", title, e)
            if report:
                self.halted.emit(f"{what}{reason}: {result.summary()}")

        self.tasks.urgent(
            lambda: link.commands.halt(reason),
            done,
            lambda exc: self.message.emit("error", title, str(exc)),
        )

    # ------------------------------------------------------------ settings
    def restore(self, settings: Any) -> None:
        self.panel.config_path.setText(str(settings.value("instrument/config", "")))
        if str(settings.value("instrument/simulated", "true")) == "false":
            self.panel.real.setChecked(True)

    def save(self, settings: Any) -> None:
        settings.setValue("instrument/config", self.panel.config_path.text())
        settings.setValue("instrument/simulated", "true" if self.panel.sim.isChecked() else "false")
