"""The GUI's link to the instrument and the run service (no widgets here).

- :class:`InstrumentLink` wraps an :class:`app.instrument.Instrument` with what the GUI needs:
  limits and motion model from the config, and the engine's device commands (a status poll,
  torque/lamp commands and the emergency stop, :mod:`app.run.commands`). Devices are reached
  only through the engine, so the limits, collision rule and lamp interlock stay enforced
  there, and a manual command never interleaves with a run.
- :class:`DocumentBridge` is the engine subscriber: it is called on the engine's thread and
  re-emits each document as a Qt signal, which Qt queues into the GUI thread.
- :class:`LiveBridge` does the same for the live estimator's results.
- :class:`LiveRun` is one run prepared with the run service (:func:`app.run.service.prepare_run`,
  the same as ``microbrdf acquire``): it subscribes the bridge and offers start, pause, resume,
  abort and emergency stop. :class:`app.gui.run_controller.RunController` drives it.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from PySide6.QtCore import QObject, Signal

from app.documents import Document
from app.engine import RunEngine, RunSettings
from app.plans import Limits, MotionParams, Plan
from app.run.commands import DeviceCommands, LampStatus, SafeResult

log = logging.getLogger(__name__)


class InstrumentLink:
    """An instrument as the GUI sees it; ``simulated`` tells the two kinds apart in the UI.

    It holds no device: the status poll, the lamp and torque commands and the emergency stop
    are the engine's device commands (:class:`app.run.commands.DeviceCommands`), serialised
    with runs and calibration steps by the instrument's device owner, refused in one line while
    a run holds the devices (lamp off and halt end that run instead), logged as documents, and
    with the lamp off read back. Every call blocks: the window calls them from its worker
    threads (:class:`app.gui.tasks.BackgroundTasks`) and gets the result by a queued signal."""

    def __init__(self, instrument: Any, simulated: bool = False, name: str = "") -> None:
        self.instrument = instrument
        self.simulated = simulated
        self.config = instrument.config
        self.name = name or instrument.name
        self.closed = False
        self.commands = DeviceCommands(instrument)

    # ------------------------------------------------------------ config
    def limits(self) -> Limits:
        return self.config.limits()

    def motion(self) -> MotionParams:
        return self.config.motion()

    # ------------------------------------------------------------ device commands (the engine's)
    def poll(self) -> dict[str, Any]:
        """Present angles, servo errors, lamp status and one detector reading."""
        return self.commands.status()

    def torque(self, on: bool) -> bool:
        return self.commands.torque(on)

    def lamp_on(self, intensity: float = 1.0) -> LampStatus:
        return self.commands.lamp_on(intensity)

    def lamp_off(self) -> SafeResult:
        return self.commands.lamp_off()

    def emergency_stop(self) -> SafeResult:
        """Stop the run or calibration step holding the devices, halt motion and switch the
        lamp off (read back), each tried whatever the other does."""
        return self.commands.halt()

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        try:
            self.instrument.close()
        except Exception as exc:
            log.error("closing the instrument: %s", exc)


class DocumentBridge(QObject):
    """An engine subscriber that re-emits every document as :attr:`document` (queued into the
    thread this object lives in, the GUI thread)."""

    document = Signal(object)

    def __call__(self, doc: Document) -> None:
        self.document.emit(doc)


class LiveBridge(QObject):
    """A live-estimator callback that re-emits each result as :attr:`result` (queued into the
    GUI thread)."""

    result = Signal(object)

    def __call__(self, res: Any) -> None:
        self.result.emit(res)


class LiveRun(QObject):
    """One run at a time on an :class:`InstrumentLink`; ``live``: the window's live estimator
    (reused run after run, so its process stays warm)."""

    def __init__(
        self, link: InstrumentLink, parent: QObject | None = None, live: Any = None
    ) -> None:
        super().__init__(parent)
        self.link = link
        self.live = live
        self.bridge = DocumentBridge(self)
        self.run: Any = None
        self.engine: RunEngine | None = None
        self.writer = None
        self.session_path: Path | None = None
        self.publish_every = 0
        self.records: dict[str, Any] = {}
        from app.run.procedure import StepHook

        #: Abort / EMERGENCY STOP while the run is prepared (its calibration, its session)
        self.hook = StepHook("the run's preparation")

    @property
    def active(self) -> bool:
        return self.engine is not None and self.engine.state in ("running", "paused", "aborting")

    def state(self) -> str:
        return self.engine.state if self.engine is not None else "idle"

    def start(
        self,
        plan: Plan,
        session_path: Path,
        metadata: dict[str, Any] | None = None,
        settings_hook: Callable[[RunSettings], RunSettings] | None = None,
    ) -> RunEngine:
        """:meth:`prepare` then :meth:`launch` (both here: blocking)."""
        self.prepare(plan, session_path, metadata, settings_hook)
        return self.launch()

    def prepare(
        self,
        plan: Plan,
        session_path: Path,
        metadata: dict[str, Any] | None = None,
        settings_hook: Callable[[RunSettings], RunSettings] | None = None,
    ) -> RunEngine:
        """Everything before the start that may block (call it from a worker thread): the run
        service's :func:`app.run.service.prepare_run` (calibration records, engine, session
        file, live estimator). :meth:`launch` then starts it."""
        from app.run.service import RunRequest, prepare_run

        if self.active:
            raise RuntimeError(f"a run is {self.engine.state}")
        self.publish_every = self._publish_every(plan)
        request = RunRequest(
            plan,
            Path(session_path),
            metadata=dict(metadata or {}),
            estimate_every=self.publish_every,
            live=self.live,
            settings_hook=settings_hook,
            hook=self.hook,
        )
        self.run = prepare_run(self.link.instrument, request, say=log.info)
        self.engine = self.run.engine
        self.writer = self.run.writer
        self.records = self.run.records
        self.session_path = self.run.path
        return self.engine

    def launch(self) -> RunEngine:
        """Subscribe the bridge and start the prepared engine."""
        engine = self.engine
        if engine is None:
            raise RuntimeError("prepare() the run first")
        engine.subscribe(self.bridge)
        self.run.start()  # a stop given while it was prepared: it ends at once, aborted
        return engine

    def discard(self) -> None:
        """Drop a prepared run that was not launched (closes its session file)."""
        if self.run is not None:
            self.run.close()
        self.engine = None

    def finished(self) -> None:
        """After the stop: the session file closed (the stop document closed it already)."""
        if self.run is not None:
            self.run.close()

    def _publish_every(self, plan: Plan) -> int:
        """Points between live estimates (put into the stream, so into the session): the
        config's ``[run] estimate_every``, but at least ~5 times a run and at most every 25."""
        every = self.link.config.run.estimate_every
        n = len(plan)
        return max(25, min(every or n, n // 5 or 1))

    def pause(self) -> None:
        if self.engine is not None:
            self.engine.pause()

    def resume(self) -> None:
        if self.engine is not None:
            self.engine.resume()

    def abort(self, reason: str = "aborted by the user") -> None:
        """Abort the run, or its preparation (the calibration step running ends, no other
        starts, the run ends before its first point)."""
        self.hook.abort(reason)
        if self.engine is not None:
            self.engine.abort(reason)

    def stop_preparation(self, reason: str = "emergency stop") -> None:
        """The emergency stop's flags, at once (no device I/O: the halt command does that)."""
        self.hook.mark(reason, emergency=True)

    def emergency_stop(self) -> SafeResult:
        """Stop the run and halt the devices now, through the engine (from a worker thread)."""
        return self.link.emergency_stop()

    def wait(self, timeout_s: float = 10.0) -> str:
        if self.engine is None:
            return "idle"
        return self.engine.wait(timeout_s)

    def progress(self):
        return self.engine.progress() if self.engine is not None else None


def default_session_path(directory: Path, plan_name: str, when: float | None = None) -> Path:
    """``<directory>/<YYYYmmdd-HHMMSS>-<plan>.h5`` (a suffix when that name exists)."""
    stamp = time.strftime("%Y%m%d-%H%M%S", time.localtime(when or time.time()))
    safe = "".join(c if c.isalnum() or c in "-_@." else "_" for c in plan_name) or "run"
    p = directory / f"{stamp}-{safe}.h5"
    k = 1
    while p.exists():
        p = directory / f"{stamp}-{safe}-{k}.h5"
        k += 1
    return p
