"""The GUI's link to the instrument and the run engine (no widgets here).

- :class:`InstrumentLink` wraps an instrument object (``app.instrument``'s, or any object with
  ``goniometer``, ``lamp``/``light_source`` and ``detector`` attributes implementing
  drivers/base.py) with what the GUI needs: the run settings, limits and motion model from the
  config, a status poll, torque/lamp commands and the emergency stop. Devices are reached only
  through it and the engine, so the limits, collision rule and lamp interlock stay enforced
  there.
- :class:`DocumentBridge` is the engine subscriber: it is called on the engine's thread and
  re-emits each document as a Qt signal, which Qt queues into the GUI thread.
- :class:`RunController` makes a :class:`app.engine.RunEngine` for a plan (with the calibration
  records, as ``microbrdf acquire`` does), subscribes the session writer (critical) and the
  bridge, publishes the GUI's live estimates into the stream (:meth:`RunController.publish`),
  and offers start, pause, resume, abort and emergency stop.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

from PySide6.QtCore import QObject, Signal

from app.documents import Document
from app.engine import RunEngine, RunSettings
from app.plans import Limits, MotionParams, Plan

log = logging.getLogger(__name__)


def _first_attr(obj: Any, *names: str) -> Any:
    for n in names:
        v = getattr(obj, n, None)
        if v is not None:
            return v
    raise AttributeError(f"{type(obj).__name__} has none of {', '.join(names)}")


class InstrumentLink:
    """An instrument as the GUI sees it; ``simulated`` tells the two kinds apart in the UI."""

    def __init__(self, instrument: Any, simulated: bool = False, name: str = "") -> None:
        self.instrument = instrument
        self.simulated = simulated
        self.goniometer = _first_attr(instrument, "goniometer", "gonio")
        self.lamp = _first_attr(instrument, "lamp", "light_source")
        self.detector = _first_attr(instrument, "detector")
        self.config = getattr(instrument, "config", None)
        self.name = name or getattr(self.config, "name", "") or type(instrument).__name__
        self.closed = False
        #: held by every GUI-side device access (poll, commands, run preparation, calibration
        #: steps) so two worker threads never talk to one port at once; not by the emergency
        #: stop, which must act at once (the drivers' stop is safe from any thread)
        self.lock = threading.RLock()

    # ------------------------------------------------------------ config
    def limits(self) -> Limits:
        if self.config is not None and hasattr(self.config, "limits"):
            return self.config.limits()
        return Limits()

    def motion(self) -> MotionParams:
        if self.config is not None and hasattr(self.config, "motion"):
            return self.config.motion()
        return MotionParams()

    def run_settings(self, plan: Plan) -> RunSettings:
        """The engine settings for ``plan``: the instrument's (app.instrument's
        ``run_settings()``) when it has them, else from its config's ``[run]`` table."""
        f = getattr(self.instrument, "run_settings", None)
        if callable(f):
            return f()
        s = RunSettings(limits=self.limits(), motion=self.motion())
        rc = getattr(self.config, "run", None)
        if rc is not None:
            s = replace(
                s,
                settle_s=rc.settle_s,
                n_average=rc.n_average,
                lamp_intensity=rc.lamp_intensity,
                lamp_timeout_s=rc.lamp_timeout_s,
                move_timeout_s=rc.move_timeout_s,
                park=rc.park,
                config_toml=getattr(self.config, "text", ""),
            )
        return s

    def prepare(self, plan: Plan) -> None:
        """Before a run: a simulated detector's acceptance is set to the plan's step (the
        grid convention, CONVENTIONS.md §3)."""
        f = getattr(self.instrument, "set_acceptance", None)
        if callable(f) and math.isfinite(plan.step_deg):
            f(plan.step_deg)

    # ------------------------------------------------------------ device access
    def poll(self) -> dict[str, Any]:
        """Present angles, servo errors, lamp status and one detector reading (blocking:
        call it from a worker thread, and not while a run owns the devices)."""
        with self.lock:
            return self._poll()

    def _poll(self) -> dict[str, Any]:
        out: dict[str, Any] = {"time": time.time()}
        g = self.goniometer
        out["positions"] = g.positions()
        hw = getattr(g, "hardware_errors", None)
        out["servo_errors"] = hw() if callable(hw) else {}
        out["torque"] = getattr(g, "torque_enabled", None)
        st = self.lamp.status()
        out["lamp"] = st
        try:
            out["reading"] = self.detector.read(1)
        except Exception as exc:  # the detector's message is shown next to its value
            out["reading_error"] = str(exc)
        return out

    def torque(self, on: bool) -> None:
        f = getattr(self.goniometer, "torque", None)
        if not callable(f):
            raise RuntimeError("this goniometer has no torque control")
        with self.lock:
            f(on)

    def lamp_on(self, intensity: float = 1.0) -> None:
        with self.lock:
            self.lamp.on(intensity)

    def lamp_off(self) -> None:
        with self.lock:
            self.lamp.off()

    def emergency_stop(self) -> list[str]:
        """Halt motion and switch the lamp off, each tried whatever the other does; returns
        the errors met (empty when both worked)."""
        errors = []
        try:
            self.goniometer.stop()
        except Exception as exc:
            errors.append(f"goniometer stop failed: {exc}")
        try:
            self.lamp.off()
        except Exception as exc:
            errors.append(f"lamp off failed: {exc}")
        return errors

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        try:
            f = getattr(self.instrument, "close", None)
            if callable(f):
                f()
            else:
                for d in (self.lamp, self.detector, self.goniometer):
                    d.close()
        except Exception as exc:
            log.error("closing the instrument: %s", exc)


class DocumentBridge(QObject):
    """An engine subscriber that re-emits every document as :attr:`document` (queued into the
    thread this object lives in, the GUI thread)."""

    document = Signal(object)

    def __call__(self, doc: Document) -> None:
        self.document.emit(doc)


class RunController(QObject):
    """One run at a time on an :class:`InstrumentLink`."""

    def __init__(self, link: InstrumentLink, parent: QObject | None = None) -> None:
        super().__init__(parent)
        self.link = link
        self.bridge = DocumentBridge(self)
        self.engine: RunEngine | None = None
        self.writer = None
        self.session_path: Path | None = None
        self.publish_every = 0
        self._published: dict[float, int] = {}
        self.records: dict[str, Any] = {}

    @property
    def active(self) -> bool:
        return self.engine is not None and self.engine.state in ("running", "paused", "aborting")

    def state(self) -> str:
        return self.engine.state if self.engine is not None else "idle"

    def start(
        self,
        plan: Plan,
        session_path: Path | None,
        metadata: dict[str, Any] | None = None,
        settings_hook: Callable[[RunSettings], RunSettings] | None = None,
    ) -> RunEngine:
        """:meth:`prepare` then :meth:`launch` (both here: blocking)."""
        self.prepare(plan, session_path, metadata, settings_hook)
        return self.launch()

    def prepare(
        self,
        plan: Plan,
        session_path: Path | None,
        metadata: dict[str, Any] | None = None,
        settings_hook: Callable[[RunSettings], RunSettings] | None = None,
    ) -> RunEngine:
        """Everything before the start that may block (call it from a worker thread): the
        calibration records (stored ones; on the simulated instrument a dark and a reference
        are measured when none fit, as ``microbrdf acquire`` does), the engine and the session
        file (created when ``session_path`` is given). :meth:`launch` then starts it."""
        if self.active:
            raise RuntimeError(f"a run is {self.engine.state}")
        with self.link.lock:
            self.link.prepare(plan)
            records, converter, dark_a = self._calibration(plan)
        settings = self.link.run_settings(plan)
        meta = {**dict(settings.metadata), "simulated": self.link.simulated, **(metadata or {})}
        settings = replace(settings, metadata=meta, dark_a=dark_a)
        if settings_hook is not None:
            settings = settings_hook(settings)
        if converter is not None:
            from app.calibration_use import CalibratedRunEngine

            engine: RunEngine = CalibratedRunEngine(
                self.link.goniometer, self.link.lamp, self.link.detector, plan, settings,
                converter=converter,
            )  # fmt: skip
        else:
            engine = RunEngine(
                self.link.goniometer, self.link.lamp, self.link.detector, plan, settings
            )
        self.records = records
        if session_path is not None:
            from app.session import SessionWriter

            calibration = {}
            if records:
                from app.calibration_use import session_calibration

                calibration = session_calibration(records)
            session_path.parent.mkdir(parents=True, exist_ok=True)
            sample = getattr(getattr(self.link.config, "sample", None), "name", "") or "unnamed"
            self.writer = SessionWriter.create(
                session_path,
                plan,
                limits=settings.limits,
                config_toml=settings.config_toml,
                instrument_attrs={"name": self.link.name, "simulated": self.link.simulated},
                sample={"name": sample},
                calibration=calibration,
                metadata=meta,
            )
            engine.subscribe(self.writer, critical=True)
        self.session_path = session_path
        self.engine = engine
        return engine

    def launch(self) -> RunEngine:
        """Subscribe the bridge and the live estimator and start the prepared engine."""
        engine = self.engine
        if engine is None:
            raise RuntimeError("prepare() the run first")
        engine.subscribe(self.bridge)
        self.publish_every = self._publish_every(engine.plan)
        self._published: dict[float, int] = {}
        engine.start()
        return engine

    def discard(self) -> None:
        """Drop a prepared run that was not launched (closes its session file)."""
        if self.writer is not None:
            self.writer.close()
        self.engine = None

    def _calibration(self, plan: Plan):
        """(records, point converter or None, dark current in A) for this run."""
        try:
            from app.calibration_use import (
                PointConverter,
                calibrate_simulated,
                dark_current,
                stored_records,
            )
        except ImportError:
            return {}, None, 0.0
        records = stored_records(self.link.name)
        ref = records.get("reference")
        acc = ref.values.get("acceptance_deg") if ref is not None else None
        stale = acc is not None and math.isfinite(plan.step_deg) and abs(acc - plan.step_deg) > 1e-9
        if self.link.simulated and (records.get("dark") is None or ref is None or stale):
            records = {**records, **calibrate_simulated(self.link.instrument, log.info)}
        if records.get("reference") is None:
            log.warning(
                "no reference calibration for %s: BRDF and V stay NaN in the session; the views "
                "show V relative to the net current",
                self.link.name,
            )
            return records, None, dark_current(records.get("dark"))
        ior = getattr(getattr(self.link.config, "sample", None), "ior", "") or None
        if ior is not None:
            from estimation.fresnel import parse_index

            ior = parse_index(ior)
        converter = PointConverter(records["reference"], plan.step_deg, ior)
        return records, converter, dark_current(records.get("dark"))

    def _publish_every(self, plan: Plan) -> int:
        """Points between estimates put into the stream (and so into the session): the
        config's ``[run] estimate_every``, but at least ~5 times a run and at most every 25."""
        every = getattr(getattr(self.link.config, "run", None), "estimate_every", 0) or 0
        n = len(plan)
        return max(25, min(every or n, n // 5 or 1))

    def publish(self, point_count: int, theta_deg: float, profile, residual_rms: float) -> bool:
        """Put the GUI's estimate into the run's stream (an estimate document the session
        stores) when ``publish_every`` points have come since the last one. Call it from a
        worker thread: the engine's dispatch lock may be held by a session flush."""
        engine = self.engine
        if engine is None or engine.state not in ("running", "paused"):
            return False
        key = round(float(theta_deg), 6)
        if point_count - self._published.get(key, 0) < self.publish_every:
            return False
        self._published[key] = point_count
        p = profile.normalised()
        engine.publish_estimate(point_count, theta_deg, p.x.tolist(), p.z.tolist(), residual_rms)
        return True

    def pause(self) -> None:
        if self.engine is not None:
            self.engine.pause()

    def resume(self) -> None:
        if self.engine is not None:
            self.engine.resume()

    def abort(self, reason: str = "aborted by the user") -> None:
        if self.engine is not None:
            self.engine.abort(reason)

    def emergency_stop(self) -> list[str]:
        """Abort the run and halt the devices now (called from a worker thread)."""
        if self.engine is not None:
            self.engine.emergency_stop()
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


def nan_to_text(x: float, fmt: str = "{:.3f}") -> str:
    return "—" if x is None or (isinstance(x, float) and math.isnan(x)) else fmt.format(x)
