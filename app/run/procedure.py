"""Calibration procedures run by the engine: documents, pause, abort, safe stop and lamp off
apply to them as to a measurement.

:class:`ProcedureEngine` is a :class:`app.engine.RunEngine` whose worker runs one procedure of
:mod:`calibration.procedures` (``fn(instrument) -> CalibrationRecord``) instead of a plan. The
procedure sees the instrument through :class:`_EngineInstrument`: every device command (a move, a
detector read, switching the lamp on, waiting for it) first passes the engine's checkpoint, so a
pause holds the procedure there, an abort ends it (lamp off, arms parked, exit status
``aborted``), and a device error is a safe stop (lamp off, motion halted, ``failed``). Its settle
waits are the engine's (cut short by an abort). The stream carries a start document (plan
``calibration <kind>``), log documents (the engine's and the procedure's) and a stop document;
:attr:`ProcedureEngine.record` is the result (None unless the procedure finished).

:data:`SEQUENCE` is the one order of a full calibration, for ``calibrate all`` and the GUI alike:
dark → mirror zero → reference (corrected by that zero).
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Any

from app.engine import RunEngine, RunSettings, _CriticalSubscriberError, one_line
from app.plans.model import points_plan
from drivers.errors import DeviceError

log = logging.getLogger(__name__)

#: The order of a full calibration (record kinds).
SEQUENCE = ("dark", "mirror_zero", "reference")

#: Device commands that pass the engine's checkpoint first.
_CHECKED = {"move", "read", "on", "wait_ready", "configure"}


class _Checked:
    """A device whose commands pass the engine's checkpoint (pause holds, abort raises)."""

    def __init__(self, device: Any, engine: ProcedureEngine) -> None:
        self._device = device
        self._engine = engine

    def __getattr__(self, name: str) -> Any:
        attr = getattr(self._device, name)
        if name not in _CHECKED:
            return attr

        def checked(*args: Any, **kw: Any) -> Any:
            self._engine._checkpoint()
            return attr(*args, **kw)

        return checked


class _EngineInstrument:
    """The instrument as a procedure run by the engine sees it."""

    def __init__(self, instrument: Any, engine: ProcedureEngine) -> None:
        self.name = instrument.name
        self.sample_changer = instrument.sample_changer
        self.acceptance_deg = instrument.acceptance_deg
        self.gonio = _Checked(instrument.gonio, engine)
        self.lamp = _Checked(instrument.lamp, engine)
        self.detector = _Checked(instrument.detector, engine)
        self.sleep = engine._settle_for_procedure


class ProcedureEngine(RunEngine):
    """Run ``fn(instrument)`` (a calibration procedure) on the engine's thread; see the module
    docstring. ``kind``: the record kind, named in the stream."""

    def __init__(
        self,
        instrument: Any,
        kind: str,
        fn: Callable[[Any], Any],
        settings: RunSettings | None = None,
    ) -> None:
        s = settings or instrument.run_settings()
        super().__init__(
            instrument.gonio, instrument.lamp, instrument.detector,
            points_plan(f"calibration {kind}", []), s, owner=instrument.owner,
        )  # fmt: skip
        self.kind = kind
        self.fn = fn
        self.view = _EngineInstrument(instrument, self)
        self.record: Any = None

    def describe(self) -> str:
        return f"calibration {self.kind}"

    def _settle_for_procedure(self, seconds: float) -> None:
        self._checkpoint()
        self._settle(seconds)

    def _body(self) -> None:
        """The procedure (the engine's :meth:`~app.engine.RunEngine._worker` ends it)."""
        with self._dispatch_lock:
            self._dispatch(self._start_doc([]))
        self._log(f"calibration {self.kind}: started")
        self.record = self.fn(self.view)
        self._log(f"calibration {self.kind}: done")
        self._finish_devices(park=self.settings.park_on_success)

    def _on_abort(self) -> None:
        self.record = None

    def _critical_reason(self, exc: _CriticalSubscriberError) -> str:
        return f"{exc.name}: {one_line(exc.exc)}"

    def _unexpected(self, exc: Exception) -> str:
        """Bad input or a bug: kept in :attr:`error` (``run_procedure`` raises it)."""
        log.info("calibration %s failed: %s", self.kind, exc)
        self.error = exc
        return one_line(exc)

    error: BaseException | None = None


def run_procedure(
    instrument: Any,
    kind: str,
    fn: Callable[[Any], Any],
    *,
    subscribers: tuple[Callable[[Any], object], ...] = (),
    on_engine: Callable[[ProcedureEngine], object] | None = None,
) -> Any:
    """Run one procedure through the engine and wait; returns its record. A device fault
    raises the DeviceError (after the safe stop), bad input its InputError, an abort a
    DeviceError-free ``RuntimeError`` naming the reason. ``on_engine`` gets the engine before
    it starts (the GUI keeps it for pause/abort; the command line for Ctrl-C)."""
    eng = ProcedureEngine(instrument, kind, fn)
    for cb in subscribers:
        eng.subscribe(cb)
    if on_engine is not None:
        on_engine(eng)
    eng.run()
    stop = eng.stop_doc
    if stop is not None and stop.exit_status == "success":
        return eng.record
    if eng.error is not None:
        raise eng.error
    reason = stop.reason if stop is not None else "no stop document"
    if stop is not None and stop.exit_status == "failed":
        raise DeviceError("calibration", f"{kind}: {reason}")
    raise ProcedureAborted(f"calibration {kind} {reason}")


class ProcedureAborted(RuntimeError):
    """A calibration step stopped by an abort (lamp off, arms parked)."""
