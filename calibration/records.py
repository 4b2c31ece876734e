"""Calibration records and the store that keeps them (docs/calibration.md).

A :class:`CalibrationRecord` is one calibration: what kind (``dark``, ``reference``,
``mirror_zero``, ``detector_range``), when (ISO 8601 UTC), on which instrument (an id string),
the values it found with their standard uncertainties (same keys, same units; units are part of
the key name: ``dark_A``, ``K_A``, ``detector_zero_error_deg`` …), the raw arrays it was fitted
from, and free notes. Records are JSON files in the user's data folder::

    <root>/<instrument>/<kind>_<YYYYmmddTHHMMSS.ffffffZ>.json

with ``root`` = ``$MICROBRDF_DATA_DIR/calibrations`` if that variable is set, else
``platformdirs.user_data_dir("microbrdf")/calibrations``. Every session that uses a record gets a
copy (:meth:`CalibrationRecord.to_session_group`, for ``SessionWriter.create(calibration=...)``),
so a session file stays self-contained when the store changes.

A record file that cannot be read back (not JSON, wrong fields, wrong types) is an
:class:`~estimation.errors.InputError` naming the file and the problem.
"""

from __future__ import annotations

import json
import math
import os
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from common import files
from common.atomic import write_atomic
from estimation.errors import InputError

#: the most a calibration record file may hold (issue 27: bounded reads); ours are a few KiB
RECORD_MAX_BYTES = 16 * files.MiB

KINDS = ("dark", "reference", "mirror_zero", "detector_range")
FORMAT_VERSION = 1
ENV_DATA_DIR = "MICROBRDF_DATA_DIR"
APP_NAME = "microbrdf"


def utc_now() -> str:
    """The present time, ISO 8601 UTC with microseconds (``2025-01-31T12:00:00.123456+00:00``)."""
    return datetime.now(UTC).isoformat(timespec="microseconds")


def _plain(value: Any) -> Any:
    """JSON-ready copy of an array value (nested lists of floats/ints)."""
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    return value


def _finite_or_none(x: float) -> float | None:
    return x if math.isfinite(x) else None


@dataclass(kw_only=True)
class CalibrationRecord:
    """One calibration. ``values`` and ``uncertainties`` (standard, 1σ) share keys and units."""

    kind: str
    created: str = field(default_factory=utc_now)
    instrument: str
    values: dict[str, float]
    uncertainties: dict[str, float] = field(default_factory=dict)
    arrays: dict[str, Any] = field(default_factory=dict)
    notes: str = ""

    def __post_init__(self) -> None:
        _validate(self, "calibration record")

    # ---------------------------------------------------------------------------- access
    def value(self, key: str) -> float:
        """``values[key]``; InputError naming the record if it is missing."""
        if key not in self.values:
            raise InputError(
                f"{self.kind} calibration of {self.created}: no value {key!r} "
                f"(has {', '.join(sorted(self.values)) or 'none'})"
            )
        return float(self.values[key])

    def uncertainty(self, key: str) -> float:
        """``uncertainties[key]``, 0.0 when none was recorded."""
        return float(self.uncertainties.get(key, 0.0))

    def summary(self) -> list[str]:
        """One line per value: ``key = value ± uncertainty``."""
        lines = []
        for k in sorted(self.values):
            v = self.values[k]
            if k in self.uncertainties:
                lines.append(f"{k} = {v:.6g} ± {self.uncertainties[k]:.2g}")
            else:
                lines.append(f"{k} = {v:.6g}")
        return lines

    # ---------------------------------------------------------------------------- JSON
    def to_dict(self) -> dict[str, Any]:
        return {
            "format_version": FORMAT_VERSION,
            "kind": self.kind,
            "created": self.created,
            "instrument": self.instrument,
            "values": {k: _finite_or_none(float(v)) for k, v in self.values.items()},
            "uncertainties": {k: _finite_or_none(float(v)) for k, v in self.uncertainties.items()},
            "arrays": {k: _plain(v) for k, v in self.arrays.items()},
            "notes": self.notes,
        }

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=1, allow_nan=False)

    @classmethod
    def from_dict(cls, d: Any, where: str = "calibration record") -> CalibrationRecord:
        """Build from :meth:`to_dict` output; InputError prefixed by ``where`` if it is bad."""
        if not isinstance(d, Mapping):
            raise InputError(f"{where}: not a JSON object")
        version = d.get("format_version", FORMAT_VERSION)
        if version != FORMAT_VERSION:
            raise InputError(f"{where}: format_version {version!r} (expected {FORMAT_VERSION})")
        missing = [k for k in ("kind", "created", "instrument", "values") if k not in d]
        if missing:
            raise InputError(f"{where}: missing {', '.join(missing)}")

        def numbers(key: str) -> dict[str, float]:
            raw = d.get(key, {})
            if not isinstance(raw, Mapping):
                raise InputError(f"{where}: {key} must be an object of numbers")
            out = {}
            for k, v in raw.items():
                if v is None:
                    out[str(k)] = math.nan
                elif isinstance(v, bool) or not isinstance(v, int | float):
                    raise InputError(f"{where}: {key}.{k} must be a number, not {v!r}")
                else:
                    out[str(k)] = float(v)
            return out

        arrays = d.get("arrays", {})
        if not isinstance(arrays, Mapping):
            raise InputError(f"{where}: arrays must be an object")
        for k in ("kind", "created", "instrument"):
            if not isinstance(d[k], str):
                raise InputError(f"{where}: {k} must be a string, not {d[k]!r}")
        notes = d.get("notes", "")
        if not isinstance(notes, str):
            raise InputError(f"{where}: notes must be a string")
        try:
            arrs = {str(k): np.asarray(v, dtype=float) for k, v in arrays.items()}
        except (TypeError, ValueError) as exc:
            raise InputError(f"{where}: arrays must hold numbers ({exc})") from None
        rec = cls.__new__(cls)
        rec.kind, rec.created, rec.instrument = d["kind"], d["created"], d["instrument"]
        rec.values, rec.uncertainties = numbers("values"), numbers("uncertainties")
        rec.arrays, rec.notes = arrs, notes
        _validate(rec, where)
        return rec

    @classmethod
    def from_json(cls, text: str, where: str = "calibration record") -> CalibrationRecord:
        try:
            d = json.loads(text)
        except json.JSONDecodeError as exc:
            raise InputError(f"{where}: not valid JSON ({exc.msg} at line {exc.lineno})") from None
        return cls.from_dict(d, where)

    # ---------------------------------------------------------------------------- sessions
    def to_session_group(self) -> dict[str, dict[str, Any]]:
        """``{"attrs": {...}, "arrays": {...}}`` for ``SessionWriter.create(calibration=…)``.

        attrs: ``kind``, ``created``, ``instrument``, ``notes``, ``format_version``,
        ``value.<key>`` and ``uncertainty.<key>`` (floats), and ``record_json`` (the whole record
        without its arrays, so :meth:`from_session_group` is exact). arrays: float arrays."""
        attrs: dict[str, Any] = {
            "kind": self.kind,
            "created": self.created,
            "instrument": self.instrument,
            "notes": self.notes,
            "format_version": FORMAT_VERSION,
        }
        for k, v in self.values.items():
            attrs[f"value.{k}"] = float(v)
        for k, v in self.uncertainties.items():
            attrs[f"uncertainty.{k}"] = float(v)
        head = self.to_dict()
        head["arrays"] = {}
        attrs["record_json"] = json.dumps(head, allow_nan=False)
        arrays = {k: np.asarray(v, dtype=float) for k, v in self.arrays.items()}
        return {"attrs": attrs, "arrays": arrays}

    @classmethod
    def from_session_group(
        cls, group: Mapping[str, Any], where: str = "session calibration"
    ) -> CalibrationRecord:
        """The record back from a group as :func:`app.session.read_session` returns it
        (``{"attrs": …, "arrays": …}``)."""
        attrs = group.get("attrs", {}) if isinstance(group, Mapping) else {}
        text = attrs.get("record_json")
        if isinstance(text, bytes):
            text = text.decode()
        if not isinstance(text, str):
            raise InputError(f"{where}: no record_json attribute")
        d = json.loads(text)
        d["arrays"] = {k: np.asarray(v).tolist() for k, v in group.get("arrays", {}).items()}
        return cls.from_dict(d, where)


def _validate(rec: CalibrationRecord, where: str) -> None:
    if rec.kind not in KINDS:
        raise InputError(f"{where}: kind {rec.kind!r} is not one of {', '.join(KINDS)}")
    if not isinstance(rec.instrument, str) or not rec.instrument:
        raise InputError(f"{where}: instrument must be a non-empty string")
    try:
        t = datetime.fromisoformat(rec.created)
    except (TypeError, ValueError):
        raise InputError(f"{where}: created {rec.created!r} is not an ISO 8601 time") from None
    if t.tzinfo is None or t.utcoffset() != UTC.utcoffset(None):
        raise InputError(f"{where}: created {rec.created!r} must be UTC")
    for key in ("values", "uncertainties"):
        raw = getattr(rec, key)
        if not isinstance(raw, Mapping):
            raise InputError(f"{where}: {key} must be a mapping of names to numbers")
        try:
            setattr(rec, key, {str(k): float(v) for k, v in raw.items()})
        except (TypeError, ValueError) as exc:
            raise InputError(f"{where}: {key} must hold numbers ({exc})") from None
    extra = sorted(set(rec.uncertainties) - set(rec.values))
    if extra:
        raise InputError(f"{where}: uncertainty {extra[0]!r} has no value")


# ---------------------------------------------------------------------------------- store
def default_root() -> Path:
    """``$MICROBRDF_DATA_DIR/calibrations``, else the platform's user data folder."""
    env = os.environ.get(ENV_DATA_DIR)
    if env:
        return Path(env) / "calibrations"
    import platformdirs

    return Path(platformdirs.user_data_dir(APP_NAME)) / "calibrations"


_SAFE = re.compile(r"[^A-Za-z0-9._-]+")


def _safe(name: str) -> str:
    s = _SAFE.sub("_", name).strip("._")
    return s or "instrument"


def _stamp(created: str) -> str:
    t = datetime.fromisoformat(created).astimezone(UTC)
    return t.strftime("%Y%m%dT%H%M%S.%fZ")


class CalibrationStore:
    """Calibration records as JSON files under ``root`` (default :func:`default_root`)."""

    def __init__(self, root: str | Path | None = None) -> None:
        self.root = Path(root) if root is not None else default_root()

    def _dir(self, instrument: str) -> Path:
        return self.root / _safe(instrument)

    def save(self, rec: CalibrationRecord) -> Path:
        """Write the record (atomically: a temporary file, then a rename); returns its path."""
        d = self._dir(rec.instrument)
        d.mkdir(parents=True, exist_ok=True)
        base = f"{rec.kind}_{_stamp(rec.created)}"
        path = d / f"{base}.json"
        k = 1
        while path.exists():
            path = d / f"{base}-{k}.json"
            k += 1
        write_atomic(path, rec.to_json())  # temporary file, fsync, rename
        return path

    @staticmethod
    def load(path: str | Path) -> CalibrationRecord:
        """Read one record file: a regular file of at most :data:`RECORD_MAX_BYTES`, read
        before it is parsed; InputError naming the file if it is not one or is damaged."""
        p = Path(path)
        try:
            text = files.read_text(p, RECORD_MAX_BYTES, "calibration record (JSON)")
        except (OSError, UnicodeDecodeError) as exc:
            raise InputError(f"{p}: cannot read calibration record ({exc})") from None
        return CalibrationRecord.from_json(text, where=str(p))

    def paths(self, kind: str | None = None, instrument: str | None = None) -> list[Path]:
        """Record files, oldest first (by the time in their names)."""
        if kind is not None and kind not in KINDS:
            raise InputError(f"calibration kind {kind!r} is not one of {', '.join(KINDS)}")
        if not self.root.is_dir():
            return []
        dirs = [self._dir(instrument)] if instrument else sorted(self.root.iterdir())
        pattern = f"{kind}_*.json" if kind else "*_*.json"
        found = [p for d in dirs if d.is_dir() for p in d.glob(pattern)]
        return sorted(found, key=lambda p: (p.name.split("_", 1)[-1], p.name))

    def list(
        self, kind: str | None = None, instrument: str | None = None
    ) -> list[CalibrationRecord]:
        """All records (optionally of one kind / instrument), oldest first."""
        recs = [self.load(p) for p in self.paths(kind, instrument)]
        return sorted(recs, key=lambda r: r.created)

    def latest(self, kind: str, instrument: str) -> CalibrationRecord | None:
        """The newest record of ``kind`` for ``instrument``, or None. A damaged newest file is
        an InputError (never silently replaced by an older calibration)."""
        paths = self.paths(kind, instrument)
        if not paths:
            return None
        rec = self.load(paths[-1])
        if rec.instrument != instrument:
            raise InputError(
                f"{paths[-1]}: record is for instrument {rec.instrument!r}, not {instrument!r}"
            )
        return rec
