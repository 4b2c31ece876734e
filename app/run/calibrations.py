"""The one calibration service: what a calibration reuses and what it measures, for
``microbrdf calibrate``, the GUI's Calibration tab and a run's preparation alike.

:func:`calibrate` takes the kinds to *measure* now (the command line's and the GUI's explicit
steps; ``all`` is :data:`ALL`) and the kinds the caller *needs* (a run: dark and reference), and
applies one rule:

- a needed record is the latest **valid** one of this instrument in the store: its instrument is
  this one, and a reference's acceptance is the detector's acceptance now (when it is known);
  one that is missing is measured when the instrument can measure it unattended (the simulated
  one), else it stays None (the caller says what that means);
- the dark a reference or a detector range subtracts is the one measured in this call, else the
  latest stored (else it is measured inside the step);
- the mirror zero a reference or a direct beam is corrected by is the one measured in this call,
  else the latest stored, whenever one exists — unless its corrected zero offsets are the ones
  the instrument's config has now (the operator put them in: applying it again would count the
  error twice);
- the steps are one plan (:func:`app.run.procedure.procedure_step` each, the record saved
  before the next begins) that the one run engine runs, under the caller's
  :class:`app.run.procedure.StepHook`, so Abort and EMERGENCY STOP end the step running and
  the plan with it, between two steps as well as in one; the detector is put back to its
  config's range after each step;
- every record measured is saved; the acceptance is recorded in it (``acceptance_deg``);
- one log line says what was reused and what was measured.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from app.plans.messages import PlanGenerator

log = logging.getLogger(__name__)

#: The order of a full calibration: dark → mirror zero → reference (corrected by that zero) →
#: detector range; ``microbrdf calibrate all`` and the GUI's Calibration tab alike.
ALL = ("dark", "mirror_zero", "reference", "detector_range")
#: The kinds the service knows, in the order it measures them.
ORDER = ("dark", "mirror_zero", "reference", "direct_beam", "detector_range")
#: Kinds that need the detector's acceptance (a record of one is valid only at that acceptance:
#: the reference; the mirror zero's arm errors do not depend on it).
ACCEPTANCE_BOUND = ("reference", "direct_beam")


@dataclass
class Calibration:
    """The outcome: ``records`` kind → record (reused or measured; None: none); ``reused`` and
    ``measured`` kinds in order; ``paths`` kind → file of each record measured; ``line``: the
    one log line."""

    records: dict[str, Any] = field(default_factory=dict)
    reused: list[str] = field(default_factory=list)
    measured: list[str] = field(default_factory=list)
    paths: dict[str, Path] = field(default_factory=dict)
    line: str = ""


class MemoryStore:
    """A calibration store kept in memory (records measured for a caller that saves them
    itself)."""

    def __init__(self) -> None:
        self.records: list[Any] = []
        self.root = "<memory>"

    def save(self, rec: Any) -> Path:
        self.records.append(rec)
        return Path(f"<memory>/{rec.kind}-{len(self.records)}")

    def latest(self, kind: str, instrument: str) -> Any:
        found = [r for r in self.records if r.kind == kind and r.instrument == instrument]
        return found[-1] if found else None


def stored_records(instrument_name: str | None, store: Any = None) -> list[Any]:
    """Every stored record of an instrument, oldest first (the GUI's Calibration table)."""
    from calibration.records import CalibrationStore

    store = store if store is not None else CalibrationStore()
    return store.list(instrument=instrument_name)


def _acceptance_now(instrument: Any, given: float | None) -> float | None:
    v = given if given is not None else getattr(instrument, "acceptance_deg", None)
    try:
        v = float(v) if v is not None else None
    except (TypeError, ValueError):
        return None
    return v if v is not None and math.isfinite(v) and v > 0 else None


def valid(rec: Any, instrument_id: str, acceptance: float | None) -> bool:
    """Whether a stored record may be reused (see the module docstring)."""
    if rec is None or rec.instrument != instrument_id:
        return False
    if rec.kind in ACCEPTANCE_BOUND and acceptance is not None:
        acc = rec.values.get("acceptance_deg")
        return acc is not None and abs(float(acc) - acceptance) <= 1e-9 * max(1.0, acceptance)
    return True


def zero_in_config(zero: Any, instrument: Any) -> bool:
    """The mirror zero's corrected offsets are the config's now (already applied there)."""
    try:
        cfg = instrument.gonio.config
    except Exception:
        return False
    applied = False
    for axis in ("light", "detector"):
        err = float(zero.values.get(f"{axis}_zero_error_deg", 0.0))
        corrected = zero.values.get(f"{axis}_zero_offset_deg")
        if corrected is None or err == 0.0:
            continue
        try:
            now = float(cfg.axis(axis).zero_offset_deg)
        except Exception:
            return False
        if abs(now - float(corrected)) > 1e-9:
            return False
        applied = True
    return applied


def _created(rec: Any) -> str:
    return str(rec.created)


def calibrate(
    instrument: Any,
    measure: Iterable[str] = (),
    need: Iterable[str] = (),
    *,
    store: Any = None,
    params: Mapping[str, Any] | None = None,
    hook: Any = None,
    say: Callable[[str], None] = log.info,
    on_record: Callable[[str, Any, Path], object] | None = None,
    unattended: bool | None = None,
) -> Calibration:
    """Measure ``measure`` and provide ``need`` by the rule of the module docstring.

    ``params``: the procedures' options — ``rho``, ``u_rho``, ``light_zero``,
    ``mirror_reflectance``, ``prompt`` (the operator's questions), ``acceptance_deg`` (given
    by the operator; else the instrument's). ``hook``: the Abort / EMERGENCY STOP hook of the
    sequence; ``on_record(kind, record, path)``: after each record measured and saved;
    ``unattended``: missing needed records may be measured (default: the instrument is
    simulated)."""
    from app.run.procedure import (
        ProcedureEngine,
        StepHook,
        open_calibration,
        procedure_step,
        run_engine,
    )
    from calibration import procedures as P
    from calibration.records import CalibrationStore

    store = store if store is not None else CalibrationStore()
    params = dict(params or {})
    hook = hook if hook is not None else StepHook("the calibration")
    if unattended is None:
        unattended = bool(getattr(instrument, "simulated", False))
    iid = P.instrument_id(instrument)
    acceptance = _acceptance_now(instrument, params.get("acceptance_deg"))
    out = Calibration()
    measure = [k.replace("-", "_") for k in measure]
    need = [k.replace("-", "_") for k in need]
    for k in (*measure, *need):
        if k not in ORDER:
            raise ValueError(f"unknown calibration kind {k!r}")

    def stored(kind: str) -> Any:
        rec = store.latest(kind, iid)
        return rec if valid(rec, iid, acceptance) else None

    todo: list[str] = []
    for kind in need:
        if kind in measure:
            continue
        rec = stored(kind)
        if rec is not None:
            out.records[kind] = rec
            out.reused.append(kind)
        elif unattended:
            todo.append(kind)
        else:
            out.records[kind] = None
    steps = [k for k in ORDER if k in measure or k in todo]

    def dark() -> Any:
        return out.records.get("dark") or stored("dark")

    def zero() -> tuple[Any, str]:
        rec = out.records.get("mirror_zero") or store.latest("mirror_zero", iid)
        if rec is None or rec.instrument != iid:
            return None, "no mirror zero"
        if zero_in_config(rec, instrument):
            return None, f"mirror zero of {_created(rec)} already in the config"
        if "mirror_zero" not in out.measured and "mirror_zero" not in out.reused:
            out.reused.append("mirror_zero")
            out.records["mirror_zero"] = rec
        return rec, f"mirror zero of {_created(rec)} applied"

    if todo:  # a run waits for these: say so before the first step
        say(
            "calibration: no valid stored " + ", ".join(k.replace("_", " ") for k in todo)
            + f" for {iid}; measuring them"
        )  # fmt: skip
    common = {"prompt": params.get("prompt"), "acceptance_deg": params.get("acceptance_deg")}
    notes: dict[str, str] = {}

    def procedure(kind: str) -> Callable[[Any], Any]:
        """The step's procedure, with the records measured or reused so far."""
        if kind == "dark":
            fn = P.run_dark
        elif kind == "mirror_zero":
            fn = partial(P.run_mirror_zero, light_zero=params.get("light_zero", "home"), **common)
        elif kind == "reference":
            d = dark()
            if d is not None and "dark" not in out.measured and "dark" not in out.reused:
                out.reused.append("dark")
                out.records["dark"] = d
            z, notes[kind] = zero()
            fn = partial(
                P.run_reference, rho=params.get("rho", 0.99), u_rho=params.get("u_rho", 0.0),
                dark=d, zero=z, **common,
            )  # fmt: skip
        elif kind == "direct_beam":
            z, notes[kind] = zero()
            fn = partial(
                P.run_direct_beam, mirror_reflectance=params.get("mirror_reflectance", 1.0),
                zero=z, **common,
            )  # fmt: skip
        else:
            fn = partial(
                P.run_detector_range, rho=params.get("rho", 0.99), dark=dark(),
                prompt=params.get("prompt"),
            )  # fmt: skip

        def step(i: Any) -> Any:
            rec = fn(i)
            i.detector.configure()  # the procedures range automatically: back to the config's
            return rec

        return step

    failed: list[BaseException] = []  # saving a record or the caller's callback failed

    def sequence(begin_step: Callable[[str], None]) -> PlanGenerator:
        """The steps as one plan: each procedure, its record saved (and given to
        ``on_record``) before the next begins."""
        yield from open_calibration(steps)
        for kind in steps:
            if hook.reason is not None:  # a stop the instrument's halt only marked
                return
            begin_step(kind)
            rec = yield from procedure_step(instrument, kind, procedure(kind))
            try:
                path = store.save(rec)
                out.records[kind] = rec
                out.measured.append(kind)
                out.paths[kind] = path
                if on_record is not None:
                    on_record(kind, rec, path)
            except Exception as exc:  # raised by calibrate() once the devices are safe
                failed.append(exc)
                return

    if steps:
        hook.check(f"calibration {steps[0]}")
        run_engine(ProcedureEngine(instrument, steps[0], sequence=sequence), hook=hook)
        if failed:
            raise failed[0]
    out.line = _line(out, notes, acceptance)
    if out.measured:
        out.line += f"; saved in {store.root}"
    say(out.line)
    return out


def _line(out: Calibration, notes: Mapping[str, str], acceptance: float | None) -> str:
    names = {k: k.replace("_", " ") for k in ORDER}
    parts = []
    if out.reused:
        parts.append(
            "reused " + ", ".join(f"{names[k]} of {_created(out.records[k])}" for k in out.reused)
        )
    if out.measured:
        measured = []
        for k in out.measured:
            extra = []
            acc = out.records[k].values.get("acceptance_deg")
            if acc is not None:
                extra.append(f"acceptance {float(acc):g} deg")
            if k in notes:
                extra.append(notes[k])
            measured.append(names[k] + (f" ({'; '.join(extra)})" if extra else ""))
        parts.append("measured " + ", ".join(measured))
    missing = [names[k] for k, r in out.records.items() if r is None]
    if missing:
        parts.append("none stored for " + ", ".join(missing))
    if not parts:
        parts.append("nothing to do")
    acc = f" at acceptance {acceptance:g} deg" if acceptance is not None else ""
    return f"calibration{acc}: " + "; ".join(parts)
