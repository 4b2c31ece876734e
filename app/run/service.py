"""The one run service: instrument, plan, session path and calibration policy in; a run out.

``microbrdf acquire`` and the GUI both call :func:`prepare_run`, so a run is prepared the same
way whatever starts it:

1. the instrument is readied for the plan (:meth:`app.instrument.Instrument.prepare_for`: the
   simulated detector's acceptance is set to the plan's step);
2. the calibration records are picked by the :data:`CalibrationPolicy`, through the one
   calibration service (:mod:`app.run.calibrations`, as ``microbrdf calibrate`` and the GUI's
   Calibration tab): ``"stored"`` — the latest valid dark and reference of the instrument (a
   reference at the detector's acceptance now); on the simulated instrument, those missing are
   measured now (the reference corrected by the stored mirror zero) and saved to the store;
   ``"session"`` — the records stored in the resumed session; ``"measure"`` — measured now
   (simulated instrument) and saved. Abort and EMERGENCY STOP end this preparation too
   (:class:`app.run.procedure.StepHook`): the step running ends, no other starts, no run;
3. the session file is created (or reopened to resume) with the same plan, limits, config,
   instrument attributes, sample, calibration and metadata;
4. the engine gets the point converter (BRDF and V), the session writer (critical) and the live
   estimator (:class:`app.run.live_estimate.LiveEstimator`, which sees every point of a resumed
   session and makes its final estimate before the stop document).

:class:`Run` is the result: ``subscribe`` more consumers (progress bar, Qt bridge), ``start``,
``wait``, ``close``.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from app.engine import RunEngine, RunSettings
from app.plans.model import Plan
from app.run.live_estimate import LiveEstimator
from estimation.errors import InputError

log = logging.getLogger(__name__)

CalibrationPolicy = Literal["stored", "session", "measure"]
POLICIES = ("stored", "session", "measure")


@dataclass
class RunRequest:
    """What to run. ``resume``: the :class:`app.session.Session` to complete (written in place
    at ``session_path``); ``ior``: the sample's refractive index as text ('' : the config's);
    ``estimate_every``: points between live estimates (None: the config's ``[run]``; 0: none);
    ``live``: a live estimator to reuse (the GUI keeps one with its process for the whole
    window); ``settings_hook``: applied to the run settings last (benchmarks pace with it);
    ``lock``: the session's lock taken before anything touched the file (else the writer takes
    it), handed to the writer, which holds it until it closes."""

    plan: Plan
    session_path: Path
    calibration: CalibrationPolicy = "stored"
    resume: Any = None
    overwrite: bool = False
    metadata: Mapping[str, Any] = field(default_factory=dict)
    ior: str = ""
    estimate_every: int | None = None
    live: LiveEstimator | None = None
    settings_hook: Callable[[RunSettings], RunSettings] | None = None
    #: the session's one-writer lock, if the caller took it early (app/session/lock.py)
    lock: Any = None
    #: the abort / emergency-stop hook of the preparation (:class:`app.run.procedure.StepHook`;
    #: None: one is made): a stop given while the run is prepared ends the calibration step
    #: running, starts no other, and the run ends at its first checkpoint, before any point
    hook: Any = None


@dataclass
class Run:
    """A prepared run: the engine with the session writer and the live estimator subscribed."""

    engine: RunEngine
    writer: Any
    records: dict[str, Any]
    live: LiveEstimator | None
    path: Path
    plan: Plan
    owns_live: bool = True
    hook: Any = None
    owner: Any = None
    #: the adaptive plan's :class:`app.plans.adaptive.AdaptivePlanner` (None: a raster)
    planner: Any = None

    def stopped_while_prepared(self) -> bool:
        """An abort or emergency stop came while the run was prepared: it is given to the
        engine (kept until its start, so the run ends at once, the session marked aborted)."""
        hook = self.hook
        if hook is None or hook.reason is None:
            return False
        (self.engine.emergency_stop if hook.emergency else self.engine.abort)(hook.reason)
        return True

    def subscribe(self, callback: Callable[[Any], object]) -> int:
        return self.engine.subscribe(callback)

    def start(self) -> None:
        self.stopped_while_prepared()
        try:
            self.engine.start()
        finally:
            self._end_preparation()
        self.stopped_while_prepared()  # a stop given as it started

    def _end_preparation(self) -> None:
        if self.owner is not None:
            self.owner.end_activity(self.hook)

    def wait(self, timeout: float | None = None) -> str:
        return self.engine.wait(timeout)

    def close(self) -> None:
        """After the run (or instead of it): the live estimator stopped (when this run made
        it) and the session file closed if the stop document did not close it."""
        self._end_preparation()
        if self.live is not None and self.owns_live:
            self.live.close()
        if self.writer is not None:
            self.writer.close()


class _NoOwner:
    """An instrument without a device owner (tests' stand-ins): no activity to record."""

    def begin_activity(self, activity: Any) -> None:
        pass

    def end_activity(self, activity: Any) -> None:
        pass


def _step(plan: Plan) -> float:
    s = plan.step_deg
    return float(s) if s is not None and math.isfinite(s) else math.nan


def pick_records(
    instrument: Any,
    plan: Plan,
    policy: CalibrationPolicy,
    *,
    session: Any = None,
    store: Any = None,
    say: Callable[[str], None] = log.info,
    session_path: Any = "SESSION.h5",
    hook: Any = None,
) -> dict[str, Any]:
    """The dark and reference records for a run (see the module docstring): the calibration
    service's (:func:`app.run.calibrations.calibrate`), as ``microbrdf calibrate`` and the GUI's
    Calibration tab use it."""
    from app.calibration_use import records_from_session
    from app.run.calibrations import calibrate
    from calibration.records import CalibrationStore

    if policy not in POLICIES:
        raise InputError(f"calibration policy: {policy!r} is not one of {', '.join(POLICIES)}")
    if policy == "session":
        if session is None or not session.calibration:
            raise InputError("calibration policy 'session': the session stores no calibration")
        say("calibration: using the records stored in the session")
        return records_from_session(session.calibration)
    store = store if store is not None else CalibrationStore()
    need = ("dark", "reference")
    measure = need if policy == "measure" and instrument.simulated else ()
    cal = calibrate(instrument, measure=measure, need=need, store=store, hook=hook, say=say)
    records: dict[str, Any] = {k: cal.records.get(k) for k in need}
    if records["reference"] is None:
        say(
            "calibration: no reference record: BRDF and V are stored as NaN "
            f"(afterwards: `microbrdf session calibrate {session_path}`)"
        )
    return records


def noise_floor_v(records: Mapping[str, Any], converter: Any) -> float:
    """The absolute noise of one V sample from the calibration: the dark record's reading
    noise (``noise_A``) through the reference, at a near-retro pair (0 without either)."""
    from app.documents import PointDoc

    dark = records.get("dark")
    if dark is None or records.get("reference") is None:
        return 0.0
    noise = float(dark.values.get("noise_A", 0.0) or 0.0)
    if not noise > 0:
        return 0.0
    doc = PointDoc(
        "", 0, 0.0, -1, 90.0, {"tilt": 90.0, "light": 87.0, "detector": 93.0}, {},
        noise, 0.0, 1, 0.0, 1.0,
    )  # fmt: skip
    _, v = converter.values(doc)
    return abs(v) if math.isfinite(v) else 0.0


def make_planner(
    plan: Plan, settings: RunSettings, records: Mapping[str, Any], converter: Any, resume: Any
) -> Any:
    """The adaptive planner of ``plan`` (app/plans/adaptive.py) with the run's limits, motion
    model and the calibration's noise floor; a resumed session's decisions and points
    preloaded, so it continues the recorded decision sequence."""
    from app.plans.adaptive import AdaptivePlanner, decisions_from_table

    planner = AdaptivePlanner(
        plan, settings.limits, settings.motion, noise_floor=noise_floor_v(records, converter)
    )
    if resume is not None:
        table = resume.decisions if resume.decisions is not None else []
        planner.preload(decisions_from_table(table), resume.points)
    return planner


def prepare_run(
    instrument: Any,
    request: RunRequest,
    *,
    store: Any = None,
    say: Callable[[str], None] = log.info,
) -> Run:
    """Everything before the start (blocking: calibration may measure): see the module
    docstring. ``instrument`` is a connected :class:`app.instrument.Instrument`."""
    from app.calibration_use import (
        CalibratedRunEngine,
        PointConverter,
        dark_current,
        session_calibration,
    )
    from app.run.procedure import StepHook
    from app.session import SessionWriter
    from estimation.fresnel import parse_index

    plan = request.plan
    step = _step(plan)
    hook = request.hook if request.hook is not None else StepHook("the run's preparation")
    hook.check("the run")
    instrument.prepare_for(plan)
    # the instrument's activity until the engine starts (Run.start): its halt and lamp off
    # commands end the preparation too, between two calibration steps as well as in one
    owner = getattr(instrument, "owner", None) or _NoOwner()
    owner.begin_activity(hook)
    try:
        records = pick_records(
            instrument,
            plan,
            request.calibration,
            session=request.resume,
            store=store,
            say=say,
            session_path=request.session_path,
            hook=hook,
        )
        hook.check("the run")  # stopped while calibrating: no session, no run
    except BaseException:
        owner.end_activity(hook)
        raise
    cfg = instrument.config
    ior_text = request.ior or cfg.sample.ior or ""
    try:
        ior = parse_index(ior_text) if ior_text else None
    except ValueError:
        raise InputError(f"--ior: {ior_text!r} is not a refractive index") from None
    meta = {**instrument.session_metadata(), "ior": ior_text, **dict(request.metadata)}
    path = Path(request.session_path)
    if request.resume is not None:
        writer = SessionWriter.resume(path, plan, lock=request.lock)
        skip = writer.completed
    else:
        path.parent.mkdir(parents=True, exist_ok=True)
        writer = SessionWriter.create(
            path,
            plan,
            limits=cfg.limits(),
            config_toml=cfg.text,
            instrument_attrs={"name": instrument.name, "simulated": bool(instrument.simulated)},
            sample=instrument.sample_info(),
            calibration=session_calibration(records),
            metadata=meta,
            overwrite=request.overwrite,
            lock=request.lock,
        )
        skip = frozenset()
    try:
        settings = instrument.run_settings(
            dark_a=dark_current(records["dark"]), skip=skip, metadata=meta
        )
        if request.settings_hook is not None:
            settings = request.settings_hook(settings)
        converter = PointConverter(records["reference"], step, ior)
        planner, to_run = None, plan
        if plan.adaptive is not None:  # the planner's batches, as a plan the engine runs
            from app.plans.adaptive import adaptive_run

            planner = make_planner(plan, settings, records, converter, request.resume)
            to_run = adaptive_run(planner, settings)
        engine = CalibratedRunEngine(
            instrument.gonio, instrument.lamp, instrument.detector, to_run, settings,
            converter=converter, owner=instrument.owner,
            what=f"the run of plan {plan.name}",
        )  # fmt: skip
        engine.planner = planner  # type: ignore[attr-defined]  # benchmarks/adaptive.py reads it
        engine.subscribe(writer, critical=True)
        every = request.estimate_every
        if every is None:
            every = cfg.run.estimate_every
        live, owns = None, True
        if every and math.isfinite(step) and records["reference"] is not None:
            if request.live is not None:
                live, owns = request.live, False
                live.every = int(every)
                live.reset(step)
            else:
                live = LiveEstimator(None, every=every, step_deg=step)
            live.publish = engine.publish_estimate
            if request.resume is not None:
                live.preload(request.resume.points)
            engine.subscribe(live)
            engine.before_stop(live.finish)
    except BaseException:
        owner.end_activity(hook)
        writer.close()
        raise
    run = Run(engine, writer, records, live, path, plan, owns, hook, owner, planner)
    run.stopped_while_prepared()  # a stop during the session's creation: kept by the engine
    return run
