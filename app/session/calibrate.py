"""Calibrating a session afterwards: BRDF and V from the stored raw readings and a reference
record (``microbrdf session calibrate``, docs/session-format.md).

The raw readings (angles, signal, its spread, samples, lamp output, time, status) are copied
untouched; ``brdf`` and ``V`` are computed point by point with the same converter an acquisition
uses (:class:`app.calibration_use.PointConverter`), so a session calibrated afterwards holds
bit for bit the values it would have had if the reference had been there during the run. The
records used replace ``/entry/calibration/{reference,dark}``, and ``/entry/calibration_applied``
gains an entry (when, program version, where the records came from, which records). A dark
record other than the session's own also sets the per-point ``dark`` column to its current (the
values replaced are kept in that entry). The file is rewritten into a temporary copy in the
current format, fsynced and renamed over the session under its lock
(:func:`app.session.inplace.replace_session`): an old (format 1) session comes out in the current
format, and a failure leaves the session as it was.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from app.calibration_use import PointConverter, dark_current
from app.documents import PointDoc
from app.session.inplace import replace_session
from app.session.lock import SessionLock
from app.session.reader import Session, read_session
from app.session.writer import applied_record, write_session
from calibration.convert import reference_constants
from calibration.records import CalibrationRecord
from estimation.errors import InputError


@dataclass(frozen=True)
class CalibrateReport:
    """What :func:`calibrate_session` did."""

    path: str
    points: int
    converted: int  # points with a finite V afterwards
    reference: str  # created time of the reference applied
    dark: str  # created time of the dark record in force ("" none)
    recalibrated: bool  # the session had BRDF/V from an earlier calibration
    warnings: tuple[str, ...]


def _doc(row: np.void) -> PointDoc:
    """A point document back from a stored row (what the acquisition's converter saw)."""
    return PointDoc(
        "session", 0, float(row["time"]), int(row["plan_index"]), float(row["theta"]),
        {"tilt": float(row["theta"]), "light": float(row["phi_i"]),
         "detector": float(row["phi_r"])},
        {"tilt": float(row["theta_measured"]), "light": float(row["phi_i_measured"]),
         "detector": float(row["phi_r_measured"])},
        float(row["signal"]), float(row["signal_std"]), int(row["n_average"]),
        float(row["dark"]), float(row["lamp_output"]), status=int(row["status"]),
    )  # fmt: skip


def session_ior(s: Session, ior: Any = None) -> Any:
    """The refractive index V is computed with: ``ior`` if given, else the session's (metadata
    ``ior``), else None (F = 1)."""
    if ior is not None:
        return ior
    text = str(s.metadata.get("ior") or "")
    if not text:
        return None
    from estimation.fresnel import parse_index

    try:
        return parse_index(text)
    except ValueError:
        raise InputError(f"{s.path}: stored refractive index {text!r} is not readable") from None


def calibrate_session(
    path: str | Path,
    reference: CalibrationRecord,
    *,
    dark: CalibrationRecord | None = None,
    source: str = "",
    ior: Any = None,
) -> CalibrateReport:
    """Compute BRDF and V of every stored point of ``path`` with ``reference`` (and ``dark``:
    None keeps the session's own dark) and record it; returns a :class:`CalibrateReport`."""
    p = Path(path)
    with SessionLock.acquire(p) as lock:  # before it is read: no run writes it meanwhile
        return _calibrate(p, lock, reference, dark, source, ior)


def _calibrate(
    p: Path,
    lock: SessionLock,
    reference: CalibrationRecord,
    dark: CalibrationRecord | None,
    source: str,
    ior: Any,
) -> CalibrateReport:
    s = read_session(p)
    if not s.closed:
        raise InputError(
            f"{p}: the session is still open for writing (status 'running'): let the run end, "
            "or resume it first (`microbrdf acquire --resume`)"
        )
    reference_constants(reference)  # a usable reference, or InputError
    if reference.kind != "reference":
        raise InputError(f"{p}: a {reference.kind!r} record is not a reference calibration")
    if dark is not None and dark.kind != "dark":
        raise InputError(f"{p}: a {dark.kind!r} record is not a dark calibration")
    warnings: list[str] = []
    step = s.step_deg if isinstance(s.step_deg, float) else math.nan
    acc = reference_constants(reference)["acceptance_deg"]
    if math.isfinite(step) and abs(acc - step) > 1e-9:
        warnings.append(
            f"the reference's detector acceptance ({acc:g} deg) differs from the plan's grid "
            f"step ({step:g} deg): V bins will not match the forward model's"
        )
    recalibrated = bool(len(s.points)) and bool(np.isfinite(s.points["V"]).any())
    points = s.points.copy()
    calibration = dict(s.calibration)
    extra: dict[str, Any] = {}
    own_dark = calibration.get("dark", {}).get("attrs", {}).get("created")
    if dark is not None and dark.created != own_dark:
        before = sorted({float(v) for v in points["dark"]})
        points["dark"] = dark_current(dark)
        calibration["dark"] = dark.to_session_group()
        extra["dark_replaced_A"] = before
    converter = PointConverter(reference, step, session_ior(s, ior))
    for k in range(len(points)):
        f, V = converter.values(_doc(points[k]))
        points["brdf"][k] = f
        points["V"][k] = V
    calibration["reference"] = reference.to_session_group()
    entry = {**applied_record(calibration, source or "session calibrate"), **extra}
    entry["points"] = int(len(points))
    msg = (
        f"calibrated afterwards ({entry['source']}): reference of {entry['reference']}"
        + (f", dark of {entry['dark']}" if entry["dark"] else "")
        + f"; {int(np.isfinite(points['V']).sum())} of {len(points)} points have V"
    )
    s2 = replace(
        s,
        points=points,
        calibration=calibration,
        calibration_applied=[*s.calibration_applied, entry],
        log=[*s.log, (time.time(), "info", msg)],
    )
    # a temporary copy beside it, fsynced and renamed over it, under the session's lock: a
    # failure (a full disk, a kill) leaves the session as it was
    replace_session(p, lambda image: write_session(s2, image), lock=lock)
    return CalibrateReport(
        str(p), len(points), int(np.isfinite(points["V"]).sum()), reference.created,
        str(calibration.get("dark", {}).get("attrs", {}).get("created", "")), recalibrated,
        tuple(warnings),
    )  # fmt: skip


__all__ = ["CalibrateReport", "calibrate_session", "session_ior"]
