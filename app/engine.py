"""The run engine: runs a plan on the devices in a worker thread and publishes documents.

The engine knows no plan. A plan is a generator of messages (:mod:`app.plans.messages`): open
the run, announce a route, lamp up, move, settle, measure a point, call a procedure step,
publish decisions, estimates and log lines, close. The engine carries out each message and
sends its result back into the generator (docs/plans.md). The raster
(:mod:`app.plans.raster`), the adaptive plan, the calibration procedures
(:mod:`app.run.procedure`) and the manual device commands (:mod:`app.run.commands`) are plans
of these messages, so pause, resume, Abort and EMERGENCY STOP act alike in all of them.

States: ``idle`` → ``running`` ⇄ ``paused`` → (``aborting``) → ``done`` | ``aborted`` |
``failed``. An abort or an emergency stop given before :meth:`RunEngine.start` (a run still being
prepared) is kept: the run then ends at its first checkpoint, before the lamp is switched on.

A point (:class:`~app.plans.messages.Measure`): move (``Goniometer.move`` returns the measured
angles), settle (``settle_s``), read (``Detector.read(n_average)``), dark subtraction
(``dark_a``), lamp check, publish. Pause, resume and abort act between any two messages once the
run is open; an abort does not wait for the device call in progress: it switches the lamp off
at once beside the worker and cuts a move, a settle wait, a lamp warm-up or a pause short, then
the worker's end reads the lamp back off and parks. Abort switches the lamp off and parks the
arms; any device error is a *safe stop*: lamp off, motion halted (``Goniometer.stop``), no
parking, and the stop document carries the one-line reason.

An emergency stop halts motion at once; the move it cuts short ends the run as ``aborted``
(lamp off, no parking), not as a fault. One end-of-run handler (:meth:`RunEngine._guarded`,
:meth:`RunEngine._end`) serves every plan.

Devices: an engine given the instrument's :class:`DeviceOwner` holds the devices from its start
to its stop document, so runs, calibration steps and device commands take them in turn (a
command waits for a command; anything is refused, :class:`DevicesBusy`, while a run or a
calibration holds them).

Subscribers: ``critical`` ones (the session writer) get each document first; if one raises, the
run stops safely (a point must never be lost), so every other subscriber that sees a point knows
it is already stored. Other subscribers that raise are logged (Python logging and a ``log``
document) and the run goes on.
"""

from __future__ import annotations

import logging
import math
import os
import re
import threading
import time
import uuid
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, replace
from typing import Any, Literal

import numpy as np

from app.documents import (
    STATUS_OK,
    STATUS_OVERFLOW,
    DecisionDoc,
    Document,
    EstimateDoc,
    LogDoc,
    PointDoc,
    StartDoc,
    StopDoc,
)
from app.plans.check import model_remaining, point_targets
from app.plans.messages import (
    Axes,
    Call,
    Checkpoint,
    Close,
    Decide,
    Elapsed,
    Estimate,
    LampUp,
    Log,
    Measure,
    Move,
    Msg,
    Open,
    PlanGenerator,
    Positions,
    Route,
    Settle,
)
from app.plans.model import Plan, PlanPoint
from app.plans.settings import RunSettings
from drivers.base import Detector, Goniometer, LightSource, check_lamp
from drivers.errors import DeviceError

log = logging.getLogger(__name__)

#: what the run, its log and its session say when the lamp could not be confirmed off
LAMP_UNKNOWN = "lamp state unknown (could not switch it off)"

State = Literal["idle", "running", "paused", "aborting", "done", "aborted", "failed"]
Subscriber = Callable[[Document], Any]


@dataclass(frozen=True)
class Progress:
    """For a progress bar: points done this run of ``total`` to do, elapsed and ETA (s)."""

    state: State
    done: int
    total: int
    elapsed_s: float
    eta_s: float


_HDF5_OS_ERROR = re.compile(r"errno = (\d+), error message = '([^']*)'")


def one_line(exc: BaseException, limit: int = 300) -> str:
    """A one-line message for ``exc``: the OS error text for an errno, else its first line."""
    errno = getattr(exc, "errno", None)
    if isinstance(exc, OSError) and errno and not exc.strerror:
        return f"{os.strerror(errno)} (errno {errno})"
    m = _HDF5_OS_ERROR.search(str(exc))
    if m:  # HDF5 wraps the OS error in a long multi-line message
        return f"{m.group(2)} (errno {m.group(1)})"
    text = " ".join(str(exc).split()) or type(exc).__name__
    return text if len(text) <= limit else text[: limit - 1] + "…"


class _Abort(Exception):
    pass


class _StepError(Exception):
    """The own error of a :class:`~app.plans.messages.Call` step (``exc``)."""

    def __init__(self, exc: BaseException) -> None:
        self.exc = exc
        super().__init__(str(exc))


class DevicesBusy(RuntimeError):
    """A run, a calibration step or a device command refused because another engine owns the
    instrument's devices; ``str()`` is one line naming both."""


class DeviceOwner:
    """Who holds one instrument's devices: at most one engine at a time (a run, a calibration
    procedure or a device command), from its :meth:`RunEngine.start` until its stop document
    is out. An engine that finds a *brief* one (a device command) waits for it (``wait_s``);
    one that finds a run or a calibration holding the devices is refused at once
    (:class:`DevicesBusy`), so manual commands are serialised with a running plan instead of
    interleaving with it on the ports."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._engine: RunEngine | None = None
        self._activity: Any = None

    @property
    def activity(self) -> Any:
        """The multi-step activity in progress on these devices (a run's preparation, a
        calibration sequence: :class:`app.run.procedure.StepHook`), whose steps are engines
        that take the devices one after another; an abort or an emergency stop given to the
        instrument (:mod:`app.run.commands`) ends it too, between its steps as well as in one
        (None: none)."""
        return self._activity

    def begin_activity(self, activity: Any) -> None:
        """``activity`` is in progress (see :attr:`activity`)."""
        with self._cond:
            self._activity = activity

    def end_activity(self, activity: Any) -> None:
        """``activity`` is over (only the one in progress can end)."""
        with self._cond:
            if self._activity is activity:
                self._activity = None

    @property
    def engine(self) -> RunEngine | None:
        """The engine that holds the devices now (None: nobody)."""
        return self._engine

    def take(self, engine: RunEngine, wait_s: float = 5.0) -> None:
        """Hold the devices for ``engine`` (see the class docstring)."""
        deadline = time.monotonic() + wait_s
        with self._cond:
            while self._engine is not None and self._engine is not engine:
                holder = self._engine
                left = deadline - time.monotonic()
                if not holder.brief or left <= 0:
                    raise DevicesBusy(
                        f"{engine.describe()} refused: {holder.describe()} owns the devices"
                        + ("" if holder.brief else " (wait for its end, or abort it)")
                    )
                self._cond.wait(left)
            self._engine = engine

    def release(self, engine: RunEngine) -> None:
        """Let the devices go (only the holder can)."""
        with self._cond:
            if self._engine is engine:
                self._engine = None
                self._cond.notify_all()

    def wait_free(self, timeout_s: float) -> bool:
        """Wait until nobody holds the devices; False after ``timeout_s``."""
        with self._cond:
            return self._cond.wait_for(lambda: self._engine is None, timeout_s)


#: Device commands of a :class:`~app.plans.messages.Call` step that pass the checkpoint first.
_CHECKED = {"move", "read", "on", "wait_ready", "configure"}


class _Checked:
    """A device whose commands pass the engine's checkpoint (pause holds, abort raises); the
    goniometer's moves and the lamp's warm-up are the engine's (an abort cuts them short)."""

    def __init__(self, device: Any, engine: RunEngine) -> None:
        self._device = device
        self._engine = engine

    def __getattr__(self, name: str) -> Any:
        attr = getattr(self._device, name)
        if name not in _CHECKED:
            return attr

        def checked(*args: Any, **kw: Any) -> Any:
            self._engine._checkpoint()
            if name == "move" and self._device is self._engine.gonio:
                return self._engine.move(*args, **kw)  # an abort cuts it short
            if name == "wait_ready" and self._device is self._engine.lamp:
                return self._engine.wait_lamp(*args, **kw)  # an abort ends the warm-up
            out = attr(*args, **kw)
            if name == "on":
                self._engine._checkpoint()  # an abort while it was switched on: off again
            return out

        return checked


class CheckedDevices:
    """The devices as a :class:`~app.plans.messages.Call` step sees them: ``gonio``, ``lamp``
    and ``detector`` whose moves, reads, lamp on, warm-up waits and detector configuration
    pass the engine's checkpoint first, and ``sleep(seconds)``, the engine's settle wait
    (cut short by an abort)."""

    def __init__(self, engine: RunEngine) -> None:
        self._engine = engine
        self.gonio = _Checked(engine.gonio, engine)
        self.lamp = _Checked(engine.lamp, engine)
        self.detector = _Checked(engine.detector, engine)

    def sleep(self, seconds: float) -> None:
        """Wait ``seconds`` (s) at a checkpoint."""
        self._engine._checkpoint()
        self._engine._settle(seconds)


class _CriticalSubscriberError(Exception):
    def __init__(self, name: str, exc: BaseException) -> None:
        self.name = name
        self.exc = exc
        super().__init__(f"{name}: {exc}")


class RunEngine:
    """Run ``plan`` on the devices; see the module docstring."""

    def __init__(
        self,
        goniometer: Goniometer,
        lamp: LightSource,
        detector: Detector,
        plan: Plan | PlanGenerator,
        settings: RunSettings | None = None,
        point_transform: Callable[[PointDoc], PointDoc] | None = None,
        owner: DeviceOwner | None = None,
        *,
        what: str | None = None,
    ) -> None:
        """``plan``: the plan to run, a generator of :mod:`app.plans.messages` (the engine
        interprets each message and sends its result back; see :meth:`_run_plan`), or a
        :class:`~app.plans.model.Plan` (points only), which runs as
        :func:`app.plans.raster.raster_plan` with these settings. ``point_transform`` maps
        each point document before anyone sees it (calibration adds the BRDF and V there), so
        the session and every consumer get the same values. ``owner``: the instrument's
        :class:`DeviceOwner`, held from :meth:`start` to the end (None: devices nobody else
        drives, as in tests of the engine alone). ``what``: what :meth:`describe` says
        (default: "the run of plan NAME")."""
        self.gonio = goniometer
        self.owner = owner
        self.point_transform = point_transform
        self._no_park = False
        self.lamp = lamp
        self.detector = detector
        self.settings = settings or RunSettings()
        if isinstance(plan, Plan):
            from app.plans.raster import raster_plan

            self.plan: Plan | None = plan
            self._plan_gen: PlanGenerator = raster_plan(plan, self.settings)
        else:
            self.plan = None
            self._plan_gen = plan
        self._what = what
        self._plan_name = plan.name if isinstance(plan, Plan) else ""
        #: what the plan returned (None until it ended normally)
        self.result: Any = None
        #: the exception a :class:`~app.plans.messages.Call` step raised that is neither a
        #: device error nor an abort (bad input, a bug of the step); None otherwise
        self.error: BaseException | None = None
        self.devices = CheckedDevices(self)
        self.uid = uuid.uuid4().hex
        self._state: State = "idle"
        self._lock = threading.RLock()  # state
        self._dispatch_lock = threading.RLock()  # document order
        self._wake = threading.Condition(self._lock)
        self._pause_requested = False
        self._abort_reason: str | None = None
        self._fatal: BaseException | None = None
        self._seq = 0
        self._subs: list[tuple[int, Subscriber, bool]] = []
        self._next_token = 0
        self._failed_subs: dict[int, int] = {}
        self._thread: threading.Thread | None = None
        self._route: list[PlanPoint] = []
        self._remaining_model: np.ndarray = np.zeros(1)
        self._projected: Callable[[], int] | None = None
        self._done = 0
        self._opened = False  # the start document is out: every message passes a checkpoint
        self._t_start = math.nan
        self._t_end = math.nan  # the run's end: the elapsed time stops there
        self._in_move = False  # the worker waits in a goniometer move
        self._cut = False  # an abort cut the move in progress short (gonio.stop)
        self._cut_idle = threading.Event()  # no abort cut in progress
        self._cut_idle.set()
        self._paused_s = 0.0  # time spent paused (not counted as elapsed)
        self._pause_t0 = math.nan  # when the present pause began
        self.stop_doc: StopDoc | None = None
        self.subscriber_errors: list[str] = []
        #: set when the lamp could not be switched off or read back off at the end
        self.lamp_unknown = False
        self._stopped = False  # the stop document is out: nothing more is published
        self._writer_failed = False  # a critical subscriber failed: no before-stop hooks
        self._before_stop: list[Callable[[], object]] = []

    # ---------------------------------------------------------------- subscribers
    def subscribe(self, callback: Subscriber, *, critical: bool = False) -> int:
        """Add a consumer of documents; ``critical``: its failure stops the run. Returns a token."""
        with self._dispatch_lock:
            token = self._next_token
            self._next_token += 1
            self._subs.append((token, callback, critical))
            # critical subscribers first, each group in subscription order
            self._subs.sort(key=lambda s: (not s[2], s[0]))
            return token

    def unsubscribe(self, token: int) -> None:
        with self._dispatch_lock:
            self._subs = [s for s in self._subs if s[0] != token]

    def publish_estimate(
        self,
        point_count: int,
        theta_deg: float,
        x: Iterable[float],
        z: Iterable[float],
        residual_rms: float = math.nan,
    ) -> bool:
        """Put a live estimate into the stream (callable from any thread). False when the run
        has already stopped (the session is closed): the estimate is dropped."""
        with self._dispatch_lock:
            if self._stopped:
                return False
            doc = EstimateDoc(
                self.uid,
                self._next_seq(),
                self.settings.clock(),
                int(point_count),
                float(theta_deg),
                tuple(map(float, x)),
                tuple(map(float, z)),
                float(residual_rms),
            )
            try:
                self._dispatch(doc)
            except _CriticalSubscriberError as exc:
                with self._lock:
                    self._fatal = exc
                    self._wake.notify_all()
            return True

    def before_stop(self, fn: Callable[[], object]) -> None:
        """Run ``fn`` on the engine's thread after the last point (devices finished, lamp off)
        and before the stop document: a live estimator's final estimate goes in there."""
        self._before_stop.append(fn)

    def _next_seq(self) -> int:
        """The next sequence number: called with the dispatch lock held, so numbers are unique
        and documents are delivered in their order."""
        s = self._seq
        self._seq += 1
        return s

    def _dispatch(self, doc: Document) -> Document:
        """Deliver ``doc`` (a point document after the point transform) to every subscriber,
        critical ones first; returns the document delivered."""
        if self.point_transform is not None and isinstance(doc, PointDoc):
            doc = self.point_transform(doc)
        with self._dispatch_lock:
            failures: list[str] = []
            for token, cb, critical in list(self._subs):
                try:
                    cb(doc)
                except Exception as exc:
                    name = getattr(cb, "__qualname__", None) or type(cb).__name__
                    if critical:
                        raise _CriticalSubscriberError(name, exc) from exc
                    log.exception("subscriber %s raised on a %s document", name, doc.kind)
                    n = self._failed_subs.get(token, 0)
                    self._failed_subs[token] = n + 1
                    msg = f"subscriber {name} raised on a {doc.kind} document: {exc}"
                    self.subscriber_errors.append(msg)
                    if n == 0 and doc.kind != "log":
                        failures.append(msg)
            for msg in failures:
                self._log(msg + " (further errors of it are not logged here)", "warning")
        return doc

    def _log(self, message: str, level: str = "info") -> None:
        """Log to Python logging and the stream; a critical subscriber failing here stops the
        run at the next point boundary."""
        getattr(log, level if level in ("debug", "info", "warning") else "error")(message)
        with self._dispatch_lock:
            try:
                self._dispatch(
                    LogDoc(self.uid, self._next_seq(), self.settings.clock(), message, level)
                )
            except _CriticalSubscriberError as exc:
                with self._lock:
                    if self._fatal is None:
                        self._fatal = exc

    # ---------------------------------------------------------------- control
    @property
    def state(self) -> State:
        return self._state

    #: a device command: a short hold of the devices that others wait for
    brief = False
    #: how long :meth:`start` waits for a device command that holds the devices (s)
    take_wait_s = 5.0

    def describe(self) -> str:
        """What this engine runs, for messages ("the run of plan paper@2")."""
        if self._what is not None:
            return self._what
        return f"the run of plan {self._plan_name}"

    def start(self) -> None:
        """Start the run in a worker thread (after taking the devices: :class:`DevicesBusy`
        when another engine holds them)."""
        with self._lock:
            if self._state != "idle":
                raise RuntimeError(f"the run engine is {self._state}, not idle")
            if self.owner is not None:
                self.owner.take(self, self.take_wait_s)
            self._state = "running" if self._abort_reason is None else "aborting"
            self._thread = threading.Thread(target=self._worker, name="run-engine", daemon=True)
            self._thread.start()

    def run(self, timeout: float | None = None) -> StopDoc | None:
        """Start and wait for the end (blocking); returns the stop document."""
        self.start()
        self.wait(timeout)
        return self.stop_doc

    def wait(self, timeout: float | None = None) -> State:
        """Wait until the worker ends (or ``timeout`` s); returns the state."""
        if self._thread is not None:
            self._thread.join(timeout)
        return self._state

    def pause(self) -> None:
        """Pause at the next point boundary."""
        with self._lock:
            if self._state in ("running", "paused"):
                self._pause_requested = True

    def resume(self) -> None:
        """Continue after a pause."""
        with self._lock:
            self._pause_requested = False
            if self._state == "paused":
                self._state = "running"
            self._wake.notify_all()

    def abort(self, reason: str = "aborted by the user") -> None:
        """Stop at the next point boundary: lamp off, arms parked, exit status ``aborted``.
        Before :meth:`start` the abort is kept: the run ends at its first checkpoint."""
        cut = False
        with self._lock:
            if self._state == "idle" and self._abort_reason is None:
                self._abort_reason = reason
            elif self._state in ("running", "paused"):
                self._abort_reason = reason
                self._state = "aborting"
                self._wake.notify_all()
                cut = not self._cut
                self._cut = True
                moving = self._in_move
                halt = not self._no_park  # an emergency stop halts the motion itself
                if cut:
                    self._cut_idle.clear()
        if cut:  # nothing is waited for: the lamp off and the move cut short now, beside the
            # worker (whatever device call or computation it is in); its end reads the lamp
            # back and parks (after this thread: its stop must never meet the parking move)
            threading.Thread(
                target=self._cut_now, args=(moving, halt), name="abort-cut", daemon=True
            ).start()

    def _cut_now(self, moving: bool, halt: bool = True) -> None:
        try:
            try:
                self.lamp.off()
            except Exception as exc:  # the worker's own end switches it off (reads it back)
                log.error("abort: lamp off failed: %s", exc)
            if halt and (moving or self._in_move):
                self._stop_moves("abort")
        finally:
            self._cut_idle.set()

    #: how long a stop keeps halting a move the worker had already begun to command (s)
    STOP_GUARD_S = 1.0

    def _stop_moves(self, what: str) -> None:
        """Halt the goniometer, and halt it again while the worker is still in a move: a move
        it began to command as the stop came (the driver's move clears an earlier stop) is
        halted within a few tens of ms, never carried to its end."""
        deadline = time.monotonic() + self.STOP_GUARD_S
        while True:
            try:
                self.gonio.stop()
            except Exception as exc:  # the stop itself must never raise into the caller
                log.error("%s: goniometer stop failed: %s", what, exc)
                return
            with self._lock:
                if not self._in_move or self._state in ("done", "aborted", "failed"):
                    return
            if time.monotonic() > deadline:
                return
            time.sleep(0.02)

    def lamp_up(self, intensity: float, timeout_s: float) -> Any:
        """Switch the lamp on and wait for it (plans and procedures): an abort given meanwhile
        switches it off again at once (the wait then ends), never after the warm-up."""
        self._checkpoint()
        self.lamp.on(intensity)
        self._checkpoint()  # an abort while it was switched on
        return self.wait_lamp(timeout_s)

    def wait_lamp(self, timeout_s: float) -> Any:
        """The lamp's warm-up wait (an abort switches the lamp off: the wait ends at once)."""
        return self.lamp.wait_ready(timeout_s)

    def move(self, targets: Mapping[str, float], **kw: Any) -> Mapping[str, float]:
        """A goniometer move of this engine's worker (plans and procedures): an abort cuts
        it short (the engine then switches the lamp off and parks)."""
        with self._lock:
            if self._abort_reason is not None:
                raise _Abort(self._abort_reason)
            self._in_move = True
        try:
            out = self.gonio.move(targets, **kw)
        finally:
            with self._lock:
                self._in_move = False
        with self._lock:  # stopped while it moved: no reading at a place it was not sent to
            if self._abort_reason is not None:
                raise _Abort(self._abort_reason)
        return out

    @property
    def abort_requested(self) -> str | None:
        """The reason of an abort or emergency stop asked for (None: none)."""
        return self._abort_reason

    def emergency_stop(self, reason: str = "emergency stop") -> None:
        """Halt motion now (torque stays on) and switch the lamp off at once (beside the
        worker, whatever it is doing), then end the run without parking: lamp off (read
        back), exit status ``aborted``. Safe to call from any thread."""
        with self._lock:
            self._no_park = True
            moving = self._in_move
        self.abort(reason)
        try:
            self.gonio.stop()
        except Exception as exc:  # the stop itself must never raise into the caller
            log.error("emergency stop: goniometer stop failed: %s", exc)
        if moving or self._in_move:  # and a move begun as the stop came: halted too
            threading.Thread(
                target=self._stop_moves, args=("emergency stop",), name="estop-guard",
                daemon=True,
            ).start()  # fmt: skip

    def progress(self) -> Progress:
        """Done/total this run and the ETA (motion model, scaled by the pace so far)."""
        with self._lock:
            done, total = self._done, len(self._route)
            end = self._t_end if math.isfinite(self._t_end) else time.monotonic()
            elapsed = end - self._t_start if math.isfinite(self._t_start) else 0.0
            paused = self._paused_s
            if math.isfinite(self._pause_t0):  # paused now: the clock stopped at the pause
                paused += end - self._pause_t0
            elapsed = max(elapsed - paused, 0.0)
            if total == 0:
                return Progress(self._state, done, total, elapsed, 0.0)
            remaining = float(self._remaining_model[min(done, total)])
            planned_so_far = float(self._remaining_model[0]) - remaining
            pace = 1.0
            if done >= 5 and planned_so_far > 0:
                pace = min(max(elapsed / planned_so_far, 0.2), 5.0)
            if self._projected is not None:  # what the plan projects beyond its route
                projected = self._projected()
                more = projected - (total - done)
                per = planned_so_far / done if done else self.settings.motion.per_point_s
                remaining += max(more, 0) * per
                total = done + max(projected, total - done)
            return Progress(self._state, done, total, elapsed, remaining * pace)

    @property
    def route(self) -> list[PlanPoint]:
        """The points this run visits, in order (known once the worker has planned)."""
        return list(self._route)

    # ---------------------------------------------------------------- worker
    def _checkpoint(self) -> None:
        """At a point boundary: honour abort, fatal subscriber errors and pause."""
        with self._lock:
            while True:
                if self._fatal is not None:
                    raise self._fatal
                if self._abort_reason is not None:
                    raise _Abort(self._abort_reason)
                if not self._pause_requested:
                    if self._state == "paused":
                        self._state = "running"
                    self._end_pause()
                    return
                if self._state != "paused":
                    self._state = "paused"
                    self._pause_t0 = time.monotonic()
                    self._lock.release()
                    try:
                        self._log("paused")
                    finally:
                        self._lock.acquire()
                    continue  # an abort or a resume given while the lock was free: not lost
                self._wake.wait()
                if not self._pause_requested and self._abort_reason is None:
                    self._lock.release()
                    try:
                        self._log("resumed")
                    finally:
                        self._lock.acquire()

    def _end_pause(self) -> None:
        """The pause (if any) is over: its time is not elapsed time (lock held)."""
        if math.isfinite(self._pause_t0):
            self._paused_s += time.monotonic() - self._pause_t0
            self._pause_t0 = math.nan

    def _settle(self, seconds: float) -> None:
        if seconds <= 0:
            return
        if self.settings.sleep is not None:
            self.settings.sleep(seconds)
            return
        with self._lock:
            self._wake.wait_for(lambda: self._abort_reason is not None, timeout=seconds)

    def _model_remaining(self, route: list[PlanPoint]) -> np.ndarray:
        """Model seconds left before point k (k = 0..n)."""
        return model_remaining(route, self.settings.motion, self.settings.settle_s)

    def _worker(self) -> None:
        """The engine's thread: :meth:`_body`, then :meth:`_end` (the one end-of-run handler of
        plans, calibration procedures and device commands)."""
        self._t_start = time.monotonic()
        try:
            try:
                result = self._guarded(self._body)
            except Exception as exc:  # the end handling itself failed: still safe, still a stop
                reason = self._unexpected(exc)
                self._safe_stop()
                result = ("failed", reason)
            self._end(*result)
        finally:
            if self.owner is not None:
                self.owner.release(self)

    def _body(self) -> None:
        """The plan (:meth:`_run_plan`); a critical subscriber's failure after its last
        message still fails the run."""
        self._run_plan()
        with self._lock:
            if self._fatal is not None:
                raise self._fatal

    def _guarded(self, body: Callable[[], object]) -> tuple[str, str]:
        """Run ``body`` and leave the instrument safe whatever happens: an abort finishes the
        devices (lamp off, park unless an emergency stop), a critical subscriber failing, a
        device error or any other exception is a safe stop. Returns (exit status, reason)."""
        try:
            body()
        except _Abort as exc:
            self._finish_devices(park=not self._no_park)
            return "aborted", str(exc)
        except _CriticalSubscriberError as exc:
            self._writer_failed = True
            self._safe_stop()
            return "failed", self._critical_reason(exc)
        except _StepError as exc:  # a step's own error (bad input): a safe stop, its reason
            log.info("%s failed: %s", self.describe(), exc.exc)
            self._safe_stop()
            return "failed", one_line(exc.exc)
        except DeviceError as exc:
            with self._lock:
                emergency = self._no_park and self._abort_reason is not None
                # a device call the abort cut short (the move stopped, the lamp switched off)
                cut = self._cut and self._abort_reason is not None
            if emergency:  # the move the emergency stop cut short (MoveAborted): not a fault
                log.info("emergency stop ended %s", one_line(exc))
                self._finish_devices(park=False)
                return "aborted", str(self._abort_reason)
            if cut:  # an abort cut the call short: lamp off (read back), then park
                log.info("abort ended %s", one_line(exc))
                self._finish_devices(park=True)
                return "aborted", str(self._abort_reason)
            self._safe_stop()
            return "failed", one_line(exc)
        except Exception as exc:  # bad input or a bug must still leave the instrument safe
            reason = self._unexpected(exc)
            self._safe_stop()
            return "failed", reason
        return "success", ""

    def _critical_reason(self, exc: _CriticalSubscriberError) -> str:
        return f"session writer failed ({exc.name}: {one_line(exc.exc)})"

    def _unexpected(self, exc: Exception) -> str:
        """The stop reason of an exception that is neither a device error nor an abort."""
        log.exception("run engine error")
        return f"internal error: {type(exc).__name__}: {one_line(exc)}"

    def _end(self, status: str, reason: str) -> None:
        """The end of every run: a lamp that may be on fails it, the before-stop hooks (not
        after the session writer failed), the stop document, the final state."""
        if self.lamp_unknown:  # never "stopped safely" over a lamp that may be on
            status = "failed"
            reason = f"{reason}; {LAMP_UNKNOWN}" if reason else LAMP_UNKNOWN
        if not self._writer_failed:
            for fn in self._before_stop:
                try:
                    fn()
                except Exception as exc:  # a consumer's last word must not touch the stop
                    log.exception("before-stop hook failed")
                    self.subscriber_errors.append(f"before-stop hook failed: {exc}")
        with self._dispatch_lock:
            stop = StopDoc(
                self.uid, self._next_seq(), self.settings.clock(), status, reason, self._done
            )
            self.stop_doc = stop
            self._stopped = True
            try:
                self._dispatch(stop)
            except _CriticalSubscriberError as exc:
                log.error("critical subscriber failed on the stop document: %s", exc)
                if status == "success":
                    stop = replace(stop, exit_status="failed", reason=str(exc))
                    self.stop_doc = stop
        with self._lock:
            self._t_end = time.monotonic()
            self._end_pause()
            self._state = {"success": "done", "aborted": "aborted"}.get(stop.exit_status, "failed")
            self._wake.notify_all()

    # ---------------------------------------------------------------- the plan's messages
    def _run_plan(self) -> None:
        """Iterate the plan: each message carried out (:meth:`_handle`) and its result sent
        back. From the start document on, every message passes the checkpoint before it is
        carried out (a pause holds there, an abort ends the plan there), and the plan has had
        the result of the one before (its bookkeeping is never cut off); long messages are cut
        short by an abort (see :meth:`abort`). The generator is closed whatever happens (its
        ``finally`` runs)."""
        gen = self._plan_gen
        reply: Any = None
        try:
            while True:
                try:
                    msg = gen.send(reply)
                except StopIteration as end:
                    self.result = end.value
                    return
                if self._opened:
                    self._checkpoint()
                reply = self._handle(msg)
        finally:
            gen.close()

    def _handle(self, msg: Msg) -> Any:
        """Carry out one message (see :mod:`app.plans.messages` for each one's meaning)."""
        s = self.settings
        if isinstance(msg, Measure):
            return self._measure(msg.point)
        if isinstance(msg, Checkpoint):
            self._checkpoint()
            return None
        if isinstance(msg, Log):
            self._log(msg.message, msg.level)
            return None
        if isinstance(msg, Move):
            return self.move(msg.targets, timeout_s=msg.timeout_s)
        if isinstance(msg, Settle):
            self._settle(msg.seconds)
            return None
        if isinstance(msg, LampUp):
            return self.lamp_up(msg.intensity, msg.timeout_s)
        if isinstance(msg, Call):
            return self._call(msg.fn)
        if isinstance(msg, Close):
            with self._lock:
                if self._fatal is not None:
                    raise self._fatal
            self._finish_devices(park=s.park_on_success if msg.park is None else msg.park)
            return None
        if isinstance(msg, Route):
            self._set_route(list(msg.points), msg.projected)
            return None
        if isinstance(msg, Open):
            with self._dispatch_lock:  # the number and the delivery in one step
                self._dispatch(
                    StartDoc(
                        self.uid, self._next_seq(), s.clock(), msg.plan_name, msg.plan_toml,
                        s.config_toml, dict(s.metadata), planned=int(msg.planned),
                        to_do=int(msg.to_do), resumed=bool(msg.resumed),
                    )
                )  # fmt: skip
            self._plan_name = msg.plan_name
            self._opened = True
            return None
        if isinstance(msg, Decide):
            with self._dispatch_lock:
                self._dispatch(
                    DecisionDoc(
                        self.uid, self._next_seq(), s.clock(), int(msg.batch), tuple(msg.rows),
                        msg.uncertainty, msg.projected_s, msg.stop_reason,
                    )
                )  # fmt: skip
            return None
        if isinstance(msg, Estimate):
            return self.publish_estimate(
                msg.point_count, msg.theta_deg, msg.x, msg.z, msg.residual_rms
            )
        if isinstance(msg, Axes):
            return tuple(self.gonio.axes)
        if isinstance(msg, Positions):
            try:
                return self.gonio.positions()
            except Exception:  # a position read failure shows up again at the first move
                return None
        if isinstance(msg, Elapsed):
            return time.monotonic() - self._t_start
        raise TypeError(f"the plan yielded {msg!r}, not a message of app.plans.messages")

    def _set_route(self, route: list[PlanPoint], projected: Callable[[], int] | None) -> None:
        """The points still to measure are ``route`` (the ones measured stay counted)."""
        with self._lock:
            done = self._done
            self._route = self._route[:done] + route
            self._remaining_model = np.concatenate(
                [np.full(done, 0.0), self._model_remaining(route)]
            )
            self._remaining_model[:done] = self._remaining_model[done]
            self._projected = projected

    def _call(self, fn: Callable[[Any], Any]) -> Any:
        """A :class:`~app.plans.messages.Call` step: ``fn(self.devices)``; an exception that is
        neither an abort nor a device error is the step's own (kept in :attr:`error`)."""
        try:
            return fn(self.devices)
        except (_Abort, _CriticalSubscriberError, DeviceError):
            raise
        except Exception as exc:
            self.error = exc
            raise _StepError(exc) from exc

    def _check_lamp(self, st, when: str) -> None:
        if when == "after warm-up" and st.on and not st.ready and not st.fault:
            when = f"after warm-up ({self.settings.lamp_timeout_s:g} s)"
        check_lamp(st, when)

    def _measure(self, p: PlanPoint) -> Document:
        s = self.settings
        axes = tuple(self.gonio.axes)
        targets = {k: v for k, v in point_targets(p).items() if k in axes}
        measured = self.move(targets, timeout_s=s.move_timeout_s)
        missing = [k for k in targets if k not in measured]
        if missing:
            raise DeviceError("goniometer", f"move returned no measured angle for {missing}")
        self._settle(s.settle_s)
        reading = self.detector.read(s.n_average)
        lamp = self.lamp.status()
        self._check_lamp(lamp, f"at point #{p.index}")
        commanded = {"tilt": p.theta_deg, "light": p.phi_i_deg, "detector": p.phi_r_deg}
        # an axis the goniometer does not have is not measured: NaN, never the commanded angle
        meas = {k: float(measured[k]) if k in measured else math.nan for k in commanded}
        with self._lock:  # an abort or emergency stop given during this point: not stored
            if self._abort_reason is not None:
                raise _Abort(self._abort_reason)
        with self._dispatch_lock:  # the number and the delivery in one step
            doc = self._dispatch(self._point_doc(p, commanded, meas, reading, lamp))
        with self._lock:
            self._done += 1
        return doc

    def _point_doc(self, p: PlanPoint, commanded, meas, reading, lamp) -> PointDoc:
        s = self.settings
        return PointDoc(
            self.uid,
            self._next_seq(),
            s.clock(),
            p.index,
            p.theta_deg,
            commanded,
            meas,
            float(reading.value),
            float(reading.std),
            int(reading.n),
            float(s.dark_a),
            float(lamp.output),
            STATUS_OVERFLOW if reading.overflow else STATUS_OK,
            range_a=float(reading.range_a),
        )  # dispatched to critical subscribers (the writer) first: stored before anyone sees it

    def _park_targets(self) -> dict[str, float]:
        if self.settings.park is not None:
            return dict(self.settings.park)
        try:
            pos = self.gonio.positions()
        except Exception:
            pos = {}
        upper = pos.get("light", 0.0) > pos.get("detector", 180.0)
        return {"light": 160.0, "detector": 20.0} if upper else {"light": 20.0, "detector": 160.0}

    def _lamp_off_verified(self) -> bool:
        """Switch the lamp off and read it back: True only when the controller says it is off
        (a message that says "lamp off" must be true); False when either step fails."""
        try:
            self.lamp.off()
            return not self.lamp.status().on
        except Exception as exc:
            log.error("lamp off failed: %s", exc)
            return False

    def _finish_devices(self, park: bool) -> None:
        """Normal end or abort: lamp off (read back), then park the arms (errors logged)."""
        if not self._lamp_off_verified():
            self._log("lamp off failed: could not switch it off or read it back", "error")
            self._safe_stop()
            return
        if park:
            # the abort's cut (if any) is over before the parking: its stop never meets it
            self._cut_idle.wait(2.0 + self.STOP_GUARD_S)
            try:
                axes = self.gonio.axes
                targets = {k: v for k, v in self._park_targets().items() if k in axes}
                if targets:
                    self.gonio.move(targets, timeout_s=self.settings.move_timeout_s)
                    self._log(f"arms parked at {targets}")
            except Exception as exc:
                if self._no_park:  # an emergency stop during the parking: it stops there
                    self._log(f"parking stopped by the emergency stop: {one_line(exc)}")
                    return
                self._log(f"parking failed: {exc}", "error")
                try:
                    self.gonio.stop()
                except Exception:
                    pass

    def _safe_stop(self) -> None:
        """After a fault: lamp off and motion halted, each attempted whatever the other does,
        and each reported only as far as it was confirmed: a lamp that cannot be switched off
        or read back sets :attr:`lamp_unknown` (the run then fails with :data:`LAMP_UNKNOWN`)."""
        lamp_ok = self._lamp_off_verified()
        if not lamp_ok:
            self.lamp_unknown = True
            self.subscriber_errors.append(LAMP_UNKNOWN)
        halted = True
        try:
            self.gonio.stop()
        except Exception as exc:
            halted = False
            log.error("goniometer stop failed during safe stop: %s", exc)
        lamp = "lamp off" if lamp_ok else LAMP_UNKNOWN
        motion = "motion halted" if halted else "motion state unknown (stop failed)"
        try:
            self._log(f"safe stop: {lamp}, {motion}", "error")
        except Exception:  # a critical subscriber may still be broken
            pass
