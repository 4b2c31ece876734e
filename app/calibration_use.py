"""How an acquisition uses calibration records: pick them, make them (simulated instrument),
and convert every point's signal into the flatland BRDF f and the visible measure V.

The records, the store and the conversions are :mod:`calibration` (records, convert,
procedures); this module only wires them into a run:

- :func:`stored_records` — the newest ``dark`` and ``reference`` records of an instrument;
- :func:`calibrate_simulated` — on the simulated instrument, a dark and a reference taken now
  by the calibration service (:mod:`app.run.calibrations`), not stored;
- :class:`PointConverter` — ``PointDoc → PointDoc`` with ``brdf`` (1/rad, via
  ``calibration.convert.signal_to_brdf``) and ``visible`` (V per unit width, via
  ``brdf_to_visible``), NaN without a reference or for an overflowed reading;
- :class:`CalibratedRunEngine` — a run engine that converts each point document before any
  subscriber (the session writer first) sees it.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Mapping
from dataclasses import replace
from typing import Any

import numpy as np

from app.documents import STATUS_OK, PointDoc
from app.engine import RunEngine
from calibration.convert import brdf_to_visible, reference_constants, signal_to_brdf
from calibration.records import CalibrationRecord, CalibrationStore
from estimation.errors import InputError

log = logging.getLogger(__name__)


def stored_records(
    instrument: str, store: CalibrationStore | None = None
) -> dict[str, CalibrationRecord | None]:
    """``{"dark": rec|None, "reference": rec|None}``: the newest of each for ``instrument``."""
    store = store or CalibrationStore()
    return {k: store.latest(k, instrument) for k in ("dark", "reference")}


def dark_current(rec: CalibrationRecord | None) -> float:
    """The dark current (A) of a dark record (0 without one)."""
    if rec is None:
        return 0.0
    for key in ("dark_A", "dark_a", "mean_A"):
        if key in rec.values:
            return float(rec.values[key])
    raise InputError(f"dark calibration of {rec.created}: no dark_A value")


def calibrate_simulated(
    inst: Any, say: Callable[[str], None] = print, hook: Any = None
) -> dict[str, CalibrationRecord]:
    """A dark and a reference taken now on the (connected) simulated instrument, by the
    calibration service (:func:`app.run.calibrations.calibrate`) with a store of its own that
    is not kept (the caller saves what it wants); the sample under test is put back."""
    from app.run.calibrations import MemoryStore, calibrate

    cal = calibrate(inst, measure=("dark", "reference"), store=MemoryStore(), hook=hook, say=say)
    return {"dark": cal.records["dark"], "reference": cal.records["reference"]}


class PointConverter:
    """Adds ``brdf`` and ``visible`` to a point document (see the module docstring).

    ``step_deg``: the grid step (V bins); ``ior``: the sample's refractive index (None: F = 1).
    """

    def __init__(
        self, reference: CalibrationRecord | None, step_deg: float, ior: Any = None
    ) -> None:
        self.reference = reference
        self.step_deg = float(step_deg)
        self.ior = ior
        self.acceptance_deg = math.nan
        if reference is not None:
            self.acceptance_deg = reference_constants(reference)["acceptance_deg"]

    def values(self, doc: PointDoc) -> tuple[float, float]:
        """(f in 1/rad, V per unit width) of a point; NaN where they cannot be had."""
        if self.reference is None or doc.status != STATUS_OK or not math.isfinite(doc.signal_a):
            return math.nan, math.nan
        pi, pr = doc.phi_i_deg, doc.phi_r_deg
        # the grid step, checked against the reference's acceptance (a point list has none)
        step = self.step_deg if math.isfinite(self.step_deg) else self.acceptance_deg
        f = float(
            signal_to_brdf(doc.signal_a, doc.dark_a, pi, pr, doc.lamp_output, self.reference, step)
        )
        if not math.isfinite(self.step_deg):
            return f, math.nan
        V = float(np.asarray(brdf_to_visible(f, pi, pr, self.step_deg, self.ior)))
        return f, V

    def __call__(self, doc: PointDoc) -> PointDoc:
        f, V = self.values(doc)
        return replace(doc, brdf=f, visible=V)


class CalibratedRunEngine(RunEngine):
    """A :class:`RunEngine` whose point documents carry ``brdf`` and ``visible`` (converted by
    ``converter`` before they are dispatched, so the session stores them and every consumer
    sees the same values)."""

    def __init__(self, *args: Any, converter: Callable[[PointDoc], PointDoc], **kw: Any) -> None:
        super().__init__(*args, point_transform=converter, **kw)
        self.converter = converter


def session_calibration(records: Mapping[str, CalibrationRecord | None]) -> dict[str, Any]:
    """The records as session groups (``SessionWriter.create(calibration=...)``)."""
    return {k: r.to_session_group() for k, r in records.items() if r is not None}


def records_from_session(groups: Mapping[str, Any]) -> dict[str, CalibrationRecord | None]:
    """The dark and reference records stored in a session (None where absent)."""
    out: dict[str, CalibrationRecord | None] = {"dark": None, "reference": None}
    for name in out:
        g = groups.get(name)
        if g is not None:
            out[name] = CalibrationRecord.from_session_group(g, f"session calibration/{name}")
    return out
