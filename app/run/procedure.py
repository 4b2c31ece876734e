"""Calibration procedures run by the engine: documents, pause, abort, safe stop and lamp off
apply to them as to a measurement.

A procedure of :mod:`calibration.procedures` (``fn(instrument) -> CalibrationRecord``) runs as a
plan, :func:`procedure_plan`, on the one :class:`app.engine.RunEngine` (:class:`ProcedureEngine`
only builds it): the procedure is one :class:`app.plans.messages.Call` step and sees the
instrument through :class:`_EngineInstrument`, whose every device command (a move, a detector
read, switching the lamp on, waiting for it) first passes the engine's checkpoint, so a pause
holds the procedure there, an abort ends it (lamp off, arms parked, exit status ``aborted``), and
a device error is a safe stop (lamp off, motion halted, ``failed``). Its settle waits are the
engine's (cut short by an abort). The stream carries a start document (plan
``calibration <kind>``), log documents (the engine's and the procedure's) and a stop document;
:attr:`ProcedureEngine.record` is the result (None unless the procedure finished).

:data:`SEQUENCE` is the one order of a full calibration, for ``calibrate all`` and the GUI alike:
dark → mirror zero → reference (corrected by that zero).

:class:`StepHook` is the abort / emergency-stop hook of a *sequence* of steps (a run's
preparation: the automatic dark and reference before its first point; ``calibrate all``; a GUI
step): the hook forwards an abort or an emergency stop to the engine running (the calibration
service runs a sequence as one plan on one engine; :func:`run_procedure` one step), and refuses
to start another, so a press between two steps is honoured as well as one during a step. While
it is active it is the instrument's :attr:`app.engine.DeviceOwner.activity`, so the
instrument's own lamp off and halt (:mod:`app.run.commands`, the GUI's EMERGENCY STOP) end it
too.
"""

from __future__ import annotations

import contextlib
import logging
import threading
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from typing import Any

from app.engine import CheckedDevices, RunEngine, RunSettings
from app.plans.messages import Call, Checkpoint, Close, Log, Open, PlanGenerator
from app.plans.model import points_plan
from drivers.errors import DeviceError

log = logging.getLogger(__name__)

#: The order of a full calibration (record kinds).
SEQUENCE = ("dark", "mirror_zero", "reference")


class _EngineInstrument:
    """The instrument as a procedure run by the engine sees it: its name, sample changer and
    acceptance, and the engine's checked devices (:class:`app.engine.CheckedDevices`)."""

    def __init__(self, instrument: Any, devices: CheckedDevices) -> None:
        self.name = instrument.name
        self.sample_changer = instrument.sample_changer
        self.acceptance_deg = instrument.acceptance_deg
        self.gonio = devices.gonio
        self.lamp = devices.lamp
        self.detector = devices.detector
        self.sleep = devices.sleep


def open_calibration(kinds: Iterable[str]) -> PlanGenerator:
    """The start document of a calibration (plan ``calibration dark, reference``)."""
    name = "calibration " + ", ".join(kinds)
    yield Open(name, points_plan(name, []).to_toml())


def procedure_step(
    instrument: Any, kind: str, fn: Callable[[Any], Any], park: bool | None = None
) -> PlanGenerator:
    """One calibration procedure ``fn(instrument) -> CalibrationRecord`` as plan messages: a
    log line, the procedure as one :class:`~app.plans.messages.Call` step (every device command
    it gives passes the engine's checkpoint), a checkpoint (an abort during its last command),
    a log line, the lamp off and the arms parked (``park``: None = the settings'). Returns the
    record."""
    yield Log(f"calibration {kind}: started")
    record = yield Call(lambda devices: fn(_EngineInstrument(instrument, devices)))
    yield Checkpoint()
    yield Log(f"calibration {kind}: done")
    yield Close(park)
    return record


def procedure_plan(
    instrument: Any, kind: str, fn: Callable[[Any], Any], park: bool | None = None
) -> PlanGenerator:
    """One calibration procedure as a plan: the start document (plan ``calibration KIND``),
    then :func:`procedure_step`. Returns the record."""
    yield from open_calibration([kind])
    return (yield from procedure_step(instrument, kind, fn, park))


class ProcedureEngine(RunEngine):
    """A run engine that runs :func:`procedure_plan` of ``fn`` (a calibration procedure) on
    ``instrument``, or the plan ``sequence(step)`` of several procedures (the calibration
    service's: :func:`app.run.calibrations.calibrate`), which calls ``step(kind)`` as each
    begins; see the module docstring. ``kind``: the record kind of the step running, named in
    the stream. :attr:`record` is what the plan returned (None unless it finished);
    :attr:`error` a step's bad-input error (``run_procedure`` raises it)."""

    def __init__(
        self,
        instrument: Any,
        kind: str,
        fn: Callable[[Any], Any] | None = None,
        settings: RunSettings | None = None,
        *,
        sequence: Callable[[Callable[[str], None]], PlanGenerator] | None = None,
    ) -> None:
        s = settings or instrument.run_settings()
        if sequence is not None:
            plan = sequence(self._begin_step)
        elif fn is not None:
            plan = procedure_plan(instrument, kind, fn)
        else:
            raise ValueError("a procedure engine needs a procedure or a sequence")
        super().__init__(
            instrument.gonio, instrument.lamp, instrument.detector, plan, s,
            owner=instrument.owner,
        )  # fmt: skip
        self.kind = kind
        self.fn = fn

    def _begin_step(self, kind: str) -> None:
        self.kind = kind

    def describe(self) -> str:
        return f"calibration {self.kind}"

    @property
    def record(self) -> Any:
        """The procedure's record (None unless it finished)."""
        return self.result


class StepHook:
    """Abort, emergency stop and pause of a sequence of engine steps (see the module
    docstring). Thread-safe: the GUI thread, a signal handler or the instrument's halt command
    call it while a worker runs the steps."""

    def __init__(self, what: str = "the calibration") -> None:
        self.what = what
        self._lock = threading.Lock()
        #: why the sequence was stopped (None: it was not)
        self.reason: str | None = None
        #: the stop was an emergency stop (no parking)
        self.emergency = False
        self._paused = False
        self.engine: RunEngine | None = None

    def describe(self) -> str:
        return self.what

    def attach(self, engine: RunEngine) -> None:
        """``engine`` is the step now (before its start): a stop or pause already asked for
        is given to it at once (an engine keeps an abort given before its start)."""
        with self._lock:
            self.engine = engine
            reason, emergency, paused = self.reason, self.emergency, self._paused
        if reason is not None:
            (engine.emergency_stop if emergency else engine.abort)(reason)
        elif paused:
            engine.pause()

    def detach(self, engine: RunEngine) -> None:
        with self._lock:
            if self.engine is engine:
                self.engine = None

    def abort(self, reason: str = "aborted by the user") -> None:
        """Stop the step running (lamp off, arms parked) and start no other."""
        with self._lock:
            if self.reason is None:
                self.reason = reason
            eng = self.engine
        if eng is not None:
            eng.abort(reason)

    def emergency_stop(self, reason: str = "emergency stop") -> None:
        """Halt the step running now (no parking, lamp off) and start no other."""
        with self._lock:
            self.emergency = True
            if self.reason is None:
                self.reason = reason
            eng = self.engine
        if eng is not None:
            eng.emergency_stop(reason)

    def mark(self, reason: str, *, emergency: bool) -> None:
        """Record a stop without touching a device (the caller's halt does that): no further
        step starts, and the one running is ended by whoever halts the instrument."""
        with self._lock:
            self.emergency = self.emergency or emergency
            if self.reason is None:
                self.reason = reason

    def pause(self) -> None:
        with self._lock:
            self._paused = True
            eng = self.engine
        if eng is not None:
            eng.pause()

    def resume(self) -> None:
        with self._lock:
            self._paused = False
            eng = self.engine
        if eng is not None:
            eng.resume()

    @property
    def paused(self) -> bool:
        return self._paused

    def check(self, what: str) -> None:
        """Raise :class:`ProcedureAborted` when the sequence was stopped (before ``what``)."""
        if self.reason is not None:
            raise ProcedureAborted(f"{what}: not started ({self.reason})")

    @contextmanager
    def active(self, instrument: Any) -> Iterator[StepHook]:
        """The instrument's activity while the block runs (see the module docstring)."""
        owner = getattr(instrument, "owner", None)
        if owner is None:
            yield self
            return
        owner.begin_activity(self)
        try:
            yield self
        finally:
            owner.end_activity(self)


def run_procedure(
    instrument: Any,
    kind: str,
    fn: Callable[[Any], Any],
    *,
    subscribers: tuple[Callable[[Any], object], ...] = (),
    on_engine: Callable[[ProcedureEngine], object] | None = None,
    hook: StepHook | None = None,
) -> Any:
    """Run one procedure through the engine and wait; returns its record. A device fault
    raises the DeviceError (after the safe stop), bad input its InputError, an abort a
    DeviceError-free ``RuntimeError`` naming the reason. ``on_engine`` gets the engine before
    it starts (the command line keeps it for Ctrl-C); ``hook``: the :class:`StepHook` of the
    sequence this step belongs to (a stopped sequence starts no step)."""
    if hook is not None:
        hook.check(f"calibration {kind}")
    return run_engine(ProcedureEngine(instrument, kind, fn), subscribers, on_engine, hook)


def run_engine(
    eng: ProcedureEngine,
    subscribers: tuple[Callable[[Any], object], ...] = (),
    on_engine: Callable[[ProcedureEngine], object] | None = None,
    hook: StepHook | None = None,
) -> Any:
    """Run a procedure engine (one procedure, or a sequence) under ``hook`` and wait; what
    its plan returned, or the error of :func:`run_procedure` (named for the step running)."""
    for cb in subscribers:
        eng.subscribe(cb)
    if on_engine is not None:
        on_engine(eng)
    if hook is not None:
        hook.attach(eng)
    try:
        eng.run()
    finally:
        if hook is not None:
            hook.detach(eng)
    stop = eng.stop_doc
    kind = eng.kind
    if stop is not None and stop.exit_status == "success":
        if hook is not None and hook.reason is not None:  # stopped as the step ended
            raise ProcedureAborted(f"calibration {kind} {hook.reason}")
        return eng.record
    if eng.error is not None:
        raise eng.error
    reason = stop.reason if stop is not None else "no stop document"
    if stop is not None and stop.exit_status == "failed":
        raise DeviceError("calibration", f"{kind}: {reason}")
    raise ProcedureAborted(f"calibration {kind} {reason}")


class ProcedureAborted(RuntimeError):
    """A calibration step stopped by an abort (lamp off, arms parked)."""


@contextlib.contextmanager
def signals_abort(hook):
    """Within the block, Ctrl-C or SIGTERM abort ``hook``'s sequence (its step at the next
    device command: lamp off; no further step) instead of raising; the old handlers back after.
    Only the main thread can take signals: elsewhere nothing changes."""
    import signal
    import threading

    def on_signal(signum, _frame) -> None:
        name = "Ctrl-C" if signum == signal.SIGINT else signal.Signals(signum).name
        hook.abort(f"interrupted ({name})")

    old = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            old[sig] = signal.signal(sig, on_signal)
    try:
        yield
    finally:
        for sig, h in old.items():
            signal.signal(sig, h)
