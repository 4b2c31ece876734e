"""The Calibration tab's controller: one step at a time, the calibration service's.

Each step is :func:`app.run.calibrations.calibrate` (as ``microbrdf calibrate`` and a run's
preparation: the stored dark and mirror zero reused), run by the engine in a worker under a
:class:`app.run.procedure.StepHook` that the run bar's Pause, Abort and EMERGENCY STOP act on.
The result is saved to the calibration store and shown with its date; the table lists the
stored records of the connected instrument. A step that needs the operator on real hardware
asks in a message box (:class:`OperatorPrompt`) and waits.
"""

from __future__ import annotations

import logging
import threading
from typing import Any

from PySide6.QtCore import QObject, Qt, Signal
from PySide6.QtWidgets import QMessageBox

from app.gui.calibration_panel import CalibrationPanel
from app.gui.link import InstrumentLink
from app.gui.tasks import BackgroundTasks

log = logging.getLogger("app.gui")


class CalibrationController(QObject):
    """See the module docstring; :attr:`hook` is the step in progress (None: none)."""

    changed = Signal()  # a step began or ended
    message = Signal(str, str, str)  # level, title, text
    aborted = Signal(str)  # an Abort / EMERGENCY STOP ended the step: what the run bar says

    def __init__(
        self,
        tasks: BackgroundTasks,
        panel: CalibrationPanel | None = None,
        parent: QObject | None = None,
    ) -> None:
        super().__init__(parent)
        self.tasks = tasks
        self.panel = panel if panel is not None else CalibrationPanel()
        self.link: InstrumentLink | None = None
        self.hook: Any = None
        self.prompter = OperatorPrompt(self)

    def phase(self) -> str | None:
        return "calibrating" if self.hook is not None else None

    def status_text(self) -> str:
        """The run bar during a step ('' otherwise): calibrating, paused or stopping."""
        h = self.hook
        if h is None:
            return ""
        state = "stopping" if h.reason else ("paused" if h.paused else "calibrating")
        return f"{state}: {h.what}"

    def set_link(self, link: InstrumentLink | None) -> None:
        self.link = link
        if link is not None:
            self.load_records()

    def load_records(self) -> None:
        name = self.link.name if self.link is not None else None

        def work() -> list:
            from app.run.calibrations import stored_records

            return stored_records(name)

        self.tasks.submit(
            work, self.panel.show_records, lambda e: log.warning("calibration records: %s", e)
        )

    def calibrate(self, kind: str, plan: Any = None) -> bool:
        """Start the step ``kind`` (dark, mirror_zero, reference) at the acceptance of ``plan``
        (None: the instrument's own); False when no instrument or a step is in progress."""
        link = self.link
        if link is None or self.hook is not None:
            return False
        from app.run.procedure import StepHook

        hook = self.hook = StepHook(f"calibration {kind}")
        inst = link.instrument
        prompt = None if link.simulated else self.prompter.ask
        self.changed.emit()

        def work() -> tuple[Any, Any]:
            from app.run.calibrations import calibrate

            if plan is not None:
                inst.prepare_for(plan)
            with hook.active(inst):
                cal = calibrate(
                    inst, measure=[kind], params={"prompt": prompt}, hook=hook, say=log.info,
                    unattended=False,
                )  # fmt: skip
            return cal.records[kind], cal.paths[kind]

        def done(result: tuple[Any, Any]) -> None:
            rec, path = result
            self.hook = None
            self.panel.show_record(kind, rec)
            log.info("calibration %s saved to %s", kind, path)
            self.changed.emit()
            self.load_records()

        def failed(exc: BaseException) -> None:
            self.hook = None
            self.panel.show_failure(kind, str(exc))
            if hook.reason is not None:  # Abort / EMERGENCY STOP: said on the run bar
                self.aborted.emit(f"calibration {kind}: {hook.reason}")
            else:
                self.message.emit("error", f"Calibration: {kind}", str(exc))
            self.changed.emit()

        self.tasks.submit(work, done, failed)
        return True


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
