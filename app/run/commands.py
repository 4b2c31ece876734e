"""Manual device commands run by the engine: a status poll, lamp on/off, torque on/off, halt.

The GUI's Instrument panel (and anything else that is not a plan) reaches the devices only
through :class:`DeviceCommands`. Each command is a short :class:`CommandEngine`, the
:class:`app.engine.RunEngine` running a plan of one :class:`app.plans.messages.Call` step (the
command), so that it

- takes the instrument's :class:`app.engine.DeviceOwner`: a command waits for another command,
  and is refused with one line (:class:`app.engine.DevicesBusy`) while a run or a calibration
  step owns the devices — except the two that make the instrument safe: ``lamp_off`` and
  ``halt`` end the run that holds the devices first (an abort; ``halt`` an emergency stop) and
  then act;
- is logged and emitted as documents (start: plan ``command <name>``, log, stop), to the
  subscribers given to :class:`DeviceCommands` (the status poll logs at debug level);
- ends as the engine's runs end: a device fault of a command that changes the instrument
  (lamp, torque, halt) is a safe stop (lamp off, motion halted), and a lamp that cannot be read
  back off is "lamp state unknown" (:data:`app.engine.LAMP_UNKNOWN`);
- reads back what it did: lamp on returns the lamp status read after the command, lamp off and
  halt return :class:`SafeResult` with the lamp as read back from the controller.

Every call blocks until the command ended: call it from a worker thread, never the GUI's.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from app.engine import LAMP_UNKNOWN, DevicesBusy, RunEngine, one_line
from app.plans.messages import Call, Open, PlanGenerator
from app.plans.model import points_plan
from common.errors import InputError
from drivers.base import LampStatus
from drivers.errors import DeviceError
from drivers.goniometer import describe_hardware_error

#: what the GUI shows of the devices (it imports no driver: the engine's commands are its
#: only way to them)
__all__ = [
    "DeviceCommands", "CommandEngine", "LampStatus", "SafeResult", "describe_hardware_error",
]  # fmt: skip

log = logging.getLogger(__name__)

#: how long a safety command waits for the run it ended to finish its own lamp off (s)
END_WAIT_S = 10.0


@dataclass(frozen=True)
class SafeResult:
    """What a lamp off or a halt achieved, as read back: ``lamp_off`` only when the controller
    says the lamp is off; ``motion_halted`` (halt only, None otherwise) when the goniometer's
    stop succeeded; ``ended``: the engine this command ended first ('' when none);
    ``errors``: one line a failure."""

    lamp_off: bool
    motion_halted: bool | None = None
    ended: str = ""
    errors: tuple[str, ...] = ()

    def summary(self) -> str:
        """One line: "lamp off (read back), motion halted"."""
        parts = ["lamp off (read back)" if self.lamp_off else LAMP_UNKNOWN]
        if self.motion_halted is not None:
            parts.append("motion halted" if self.motion_halted else "motion state unknown")
        if self.ended:
            parts.append(f"{self.ended} ended")
        return ", ".join(parts)


class CommandEngine(RunEngine):
    """One device command ``fn(engine) -> result`` run by the engine (see the module
    docstring). ``actuates``: the command changes the instrument, so a fault is a safe stop
    (a status poll commands nothing: its fault is only reported); ``exclusive``: take the
    devices (False only for a halt that must act beside a run stuck in a device call)."""

    brief = True

    def __init__(
        self,
        instrument: Any,
        name: str,
        fn: Callable[[CommandEngine], Any],
        *,
        actuates: bool = True,
        exclusive: bool = True,
        log_level: str = "info",
        take_wait_s: float = 5.0,
    ) -> None:
        super().__init__(
            instrument.gonio, instrument.lamp, instrument.detector, self._plan(name),
            instrument.run_settings(), owner=instrument.owner if exclusive else None,
            what=f"the command {name}",
        )  # fmt: skip
        self.instrument = instrument
        self.name = name
        self.fn = fn
        self.actuates = actuates
        self.log_level = log_level
        self.take_wait_s = take_wait_s
        self.result: Any = None
        self.error: BaseException | None = None

    def say(self, message: str, level: str | None = None) -> None:
        """A log line of this command (its documents and Python logging)."""
        self._log(message, level or self.log_level)

    def _plan(self, name: str) -> PlanGenerator:
        """The command as a plan: the start document (plan ``command NAME``), then the command
        as one :class:`~app.plans.messages.Call` step, given this engine (no lamp off, no
        parking after it: a lamp switched on stays on); returns the command's result."""
        title = f"command {name}"
        yield Open(title, points_plan(title, []).to_toml())
        return (yield Call(self._call_fn))

    def _call_fn(self, _devices: Any) -> Any:
        try:
            return self.fn(self)
        except Exception as exc:  # kept for execute(), whatever kind of error it is
            self.error = exc
            raise

    def _safe_stop(self) -> None:
        if self.actuates:
            super()._safe_stop()

    def execute(self) -> Any:
        """Run the command and wait; its result, or its error raised (a refusal:
        :class:`DevicesBusy`; a fault: the DeviceError, or one saying the lamp state is
        unknown when the safe stop could not confirm the lamp off)."""
        self.run()
        stop = self.stop_doc
        if stop is not None and stop.exit_status == "success":
            return self.result
        if self.lamp_unknown:
            first = one_line(self.error) if self.error is not None else ""
            raise DeviceError("light source", f"{first}; {LAMP_UNKNOWN}" if first else LAMP_UNKNOWN)
        if self.error is not None:
            raise self.error
        raise DeviceError("instrument", stop.reason if stop is not None else "no stop document")


class DeviceCommands:
    """The engine's manual device commands on one connected instrument (see the module
    docstring). ``subscribers``: document consumers of every command."""

    def __init__(
        self, instrument: Any, subscribers: tuple[Callable[[Any], object], ...] = ()
    ) -> None:
        self.instrument = instrument
        self.subscribers = list(subscribers)

    # ------------------------------------------------------------------ commands
    def status(self) -> dict[str, Any]:
        """Present angles, servo errors, torque, lamp status and one detector reading
        (``reading_error`` instead when the detector cannot be read)."""

        def poll(e: CommandEngine) -> dict[str, Any]:
            out: dict[str, Any] = {"time": time.time(), "positions": e.gonio.positions()}
            diag = self.instrument.servo_diagnostics
            out["servo_errors"] = diag.hardware_errors() if diag is not None else {}
            out["torque"] = diag.torque_enabled if diag is not None else None
            out["lamp"] = e.lamp.status()
            try:
                out["reading"] = e.detector.read(1)
            except DeviceError as exc:  # shown next to the detector's value
                out["reading_error"] = str(exc)
            e.say("status read")
            return out

        return self._run("status", poll, actuates=False, log_level="debug")

    def lamp_on(self, intensity: float = 1.0) -> LampStatus:
        """Switch the lamp on at ``intensity`` (fraction of full output); returns the status
        read back after the command (a lamp still warming up is on but not ready)."""
        if not 0.0 <= intensity <= 1.0:
            raise InputError(f"lamp intensity {intensity:g}: must be in 0 … 1")

        def on(e: CommandEngine) -> LampStatus:
            e.lamp.on(intensity)
            st = e.lamp.status()
            if not st.on:
                raise DeviceError("light source", "switched on but the controller says off")
            e.say(f"lamp on at {intensity:g}: output {st.output:.3f}")
            return st

        return self._run("lamp on", on)

    def lamp_off(self) -> SafeResult:
        """Switch the lamp off and read it back; a run or calibration holding the devices is
        aborted first (its own end switches the lamp off too)."""
        ended = self._end_holder("lamp switched off by the user", emergency=False)

        def off(e: CommandEngine) -> SafeResult:
            if not e._lamp_off_verified():
                raise DeviceError("light source", "lamp off not confirmed by the controller")
            e.say("lamp off (read back)")
            return SafeResult(lamp_off=True, ended=ended)

        return self._run_safety("lamp off", off)

    def torque(self, on: bool) -> bool:
        """Torque on (holding the present position) or off on every axis; returns the
        driver's torque state afterwards."""
        diag = self.instrument.servo_diagnostics
        if diag is None:
            raise DeviceError("goniometer", "this goniometer has no torque control")

        def torque(e: CommandEngine) -> bool:
            diag.torque(on)
            e.say(f"torque {'on' if on else 'off'}")
            return bool(diag.torque_enabled)

        return self._run(f"torque {'on' if on else 'off'}", torque)

    def halt(self, reason: str = "emergency stop") -> SafeResult:
        """The emergency stop: the activity and the engine holding the devices are stopped at
        once (motion halted, no parking, no further step), the goniometer is halted and the
        lamp switched off and read back at once beside them (a step stuck in a long device
        call cannot delay it), and again, through the engine, once the holder has ended (up
        to :data:`END_WAIT_S`); each tried whatever the other does. Never refused.
        ``reason``: what the stopped run's stop document says."""
        busy = self._stop_activity(reason, emergency=True)

        def halt(e: CommandEngine) -> SafeResult:
            errors: list[str] = []
            halted = True
            try:
                e.gonio.stop()
            except Exception as exc:
                halted = False
                errors.append(f"goniometer stop failed: {one_line(exc)}")
            lamp_off = e._lamp_off_verified()
            if not lamp_off:
                errors.append(f"lamp off failed: {LAMP_UNKNOWN}")
            res = SafeResult(lamp_off, halted, "", tuple(errors))
            e.say(f"{reason}: {res.summary()}", "warning" if errors else "info")
            return res

        if busy:  # at once, beside the holder (the drivers' stop and lamp off are thread-safe)
            try:
                self._run("halt", halt, actuates=False, exclusive=False)
            except Exception as exc:  # the exclusive halt below reports it again
                log.error("%s: immediate halt failed: %s", reason, one_line(exc))
        ended = self._wait_holder(reason)
        # a halt commands nothing the safe stop could make safer
        res = self._run_safety("halt", halt, actuates=False, take_wait_s=1.0)
        return SafeResult(res.lamp_off, res.motion_halted, ended or busy, res.errors)

    # ------------------------------------------------------------------ helpers
    def _run(self, name: str, fn: Callable[[CommandEngine], Any], **kw: Any) -> Any:
        eng = CommandEngine(self.instrument, name, fn, **kw)
        for cb in self.subscribers:
            eng.subscribe(cb)
        return eng.execute()

    def _run_safety(self, name: str, fn: Callable[[CommandEngine], Any], **kw: Any) -> Any:
        """A command that makes the instrument safe is never refused: when the devices are
        still held (a run that did not end in time, a command stuck in a device call) it acts
        beside the holder (the drivers' stop and lamp off are safe from another thread)."""
        try:
            return self._run(name, fn, **kw)
        except DevicesBusy as exc:
            log.warning("%s: %s; acting anyway", name, exc)
            return self._run(name, fn, exclusive=False, **kw)

    def _stop_activity(self, reason: str, *, emergency: bool) -> str:
        """Stop the activity (a run's preparation, a calibration sequence) and the run or
        calibration that hold the devices (abort, or emergency stop), without waiting;
        returns what was stopped ('' when nothing)."""
        owner = self.instrument.owner
        what = []
        activity = owner.activity
        if activity is not None:
            (activity.emergency_stop if emergency else activity.abort)(reason)
            what.append(activity.describe())
        holder = owner.engine
        if holder is not None and not holder.brief:
            what.append(holder.describe())
            log.warning("%s: ending %s", reason, holder.describe())
            if emergency:
                holder.emergency_stop(reason)
            else:
                holder.abort(reason)
        return ", ".join(dict.fromkeys(what))

    def _wait_holder(self, reason: str) -> str:
        """Wait for the run or calibration holding the devices to end; what it was."""
        holder = self.instrument.owner.engine
        if holder is None or holder.brief:
            return ""
        what = holder.describe()
        if not self.instrument.owner.wait_free(END_WAIT_S):
            log.error("%s: %s did not end within %g s", reason, what, END_WAIT_S)
        return what

    def _end_holder(self, reason: str, *, emergency: bool) -> str:
        """End the activity and the run or calibration that holds the devices (abort, or
        emergency stop) and wait for its end; returns what it was ('' when nobody held
        them)."""
        stopped = self._stop_activity(reason, emergency=emergency)
        return self._wait_holder(reason) or stopped
