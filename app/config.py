"""Instrument configuration from TOML: devices, run settings, sample (docs/acquisition.md).

Tables::

    [instrument]      name = "lab-1"                       (optional; names calibration records)
    [goniometer]      drivers.goniometer.GoniometerConfig   (+ [goniometer.axes.<name>])
    [light_source]    drivers.light_source.LampConfig
    [detector]        drivers.detector.DetectorConfig
    [run]             RunConfig: settle_s, n_average, lamp_intensity, lamp_timeout_s, ...
    [sample]          SampleConfig: name, profile, ior, notes
    [simulator]       only read by the simulated instrument (app/instrument.py); ignored on
                      hardware

Every problem is an :class:`estimation.errors.InputError` whose one line names the file, the
table and key, and what is wrong, e.g.
``lab.toml: [goniometer.axes.light] servo_id: must be an integer 0–252, not 300``.
The device tables are validated by the drivers' own ``from_dict(..., where=...)``.
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from app.plans.check import AxisMotion, Limits, MotionParams
from common import files
from common.tomlfile import TOML_MAX_BYTES, dump_toml, read_toml, toml_value  # noqa: F401
from drivers.detector import DetectorConfig
from drivers.goniometer import GoniometerConfig
from drivers.light_source import LampConfig
from estimation.errors import InputError

TABLES = ("instrument", "goniometer", "light_source", "detector", "run", "sample", "simulator")


@dataclass(frozen=True)
class RunConfig:
    """How each point is measured (``[run]``).

    ``settle_s``: wait after each move (s); ``n_average``: detector readings per point;
    ``lamp_intensity``: lamp set point (fraction of full scale, 0 < x ≤ 1); ``lamp_timeout_s``:
    warm-up limit (s); ``move_timeout_s``: per-move limit beyond the motion model (s; None: the
    goniometer's); ``overhead_s``: per-point bus/lamp/file cost assumed by the ETA (s);
    ``park``: axis → degrees to park the arms at the end (None: the engine's default);
    ``estimate_every``: points between live estimates (0: none).
    """

    settle_s: float = 0.2
    n_average: int = 1
    lamp_intensity: float = 1.0
    lamp_timeout_s: float = 120.0
    move_timeout_s: float | None = None
    overhead_s: float = 0.005
    park: Mapping[str, float] | None = None
    estimate_every: int = 500


@dataclass(frozen=True)
class SampleConfig:
    """What is measured (``[sample]``): a name, an optional profile CSV (the simulated sample),
    an optional refractive index (text, e.g. ``"1.5"`` or ``"0.2+3.4j"``; none: F = 1)."""

    name: str = ""
    profile: str = ""
    ior: str = ""
    notes: str = ""


@dataclass(frozen=True)
class InstrumentConfig:
    """A whole instrument config; ``text`` is the TOML as read (stored in every session)."""

    source: str
    name: str
    goniometer: GoniometerConfig
    light_source: LampConfig
    detector: DetectorConfig
    run: RunConfig
    sample: SampleConfig
    simulator: Mapping[str, Any] = field(default_factory=dict)
    text: str = ""

    def limits(self) -> Limits:
        """Soft limits and arm separation of the goniometer, for plan checks."""
        return Limits(
            axes={a.name: (a.min_deg, a.max_deg) for a in self.goniometer.axes},
            min_separation_deg=self.goniometer.min_separation_deg,
        )

    def integration_s(self) -> float:
        """Detector time per point (s): n_average readings of NPLC line cycles each."""
        d = self.detector
        return self.run.n_average * d.nplc / d.line_frequency_hz

    def motion(self) -> MotionParams:
        """The motion model (velocities as the servos really run them, after unit rounding)."""
        return MotionParams(
            axes={
                a.name: AxisMotion(a.effective_velocity_deg_s, a.effective_accel_deg_s2)
                for a in self.goniometer.axes
            },
            settle_s=self.run.settle_s,
            integration_s=self.integration_s(),
            overhead_s=self.run.overhead_s,
        )


# ------------------------------------------------------------------------------- parsing
def _bad(where: str, key: str, problem: str) -> InputError:
    return InputError(f"{where} {key}: {problem}")


def _num(d: Mapping[str, Any], key: str, where: str, default: float, lo: float, hi: float) -> float:
    v = d.get(key, default)
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise _bad(where, key, f"must be a number, not {v!r}")
    if not (math.isfinite(v) and lo <= v <= hi):
        raise _bad(where, key, f"must be in [{lo:g}, {hi:g}], not {v!r}")
    return float(v)


def _int(d: Mapping[str, Any], key: str, where: str, default: int, lo: int, hi: int) -> int:
    v = d.get(key, default)
    if isinstance(v, bool) or not isinstance(v, int):
        raise _bad(where, key, f"must be an integer, not {v!r}")
    if not lo <= v <= hi:
        raise _bad(where, key, f"must be in {lo}–{hi}, not {v!r}")
    return int(v)


def _str(d: Mapping[str, Any], key: str, where: str) -> str:
    v = d.get(key, "")
    if not isinstance(v, str):
        raise _bad(where, key, f"must be a string, not {v!r}")
    return v


def _unknown(d: Mapping[str, Any], allowed: set[str], where: str) -> None:
    extra = sorted(set(d) - allowed)
    if extra:
        raise _bad(where, extra[0], f"unknown key (allowed: {', '.join(sorted(allowed))})")


def _table(d: Mapping[str, Any], name: str, required: bool) -> Mapping[str, Any]:
    if name not in d:
        if required:
            raise InputError(f"[{name}]: missing table")
        return {}
    t = d[name]
    if not isinstance(t, Mapping):
        raise InputError(f"[{name}]: must be a table, not {t!r}")
    return t


def run_config_from_dict(d: Mapping[str, Any], where: str = "[run]") -> RunConfig:
    """Validate the ``[run]`` table."""
    _unknown(d, set(RunConfig.__dataclass_fields__), where)
    park = d.get("park")
    if park is not None:
        if not isinstance(park, Mapping) or not park:
            raise _bad(where, "park", f"must be a table axis = degrees, not {park!r}")
        park = {str(k): _num(park, k, f"{where} park", 0.0, 0.0, 180.0) for k in park}
    move_timeout = d.get("move_timeout_s")
    if move_timeout is not None:
        move_timeout = _num(d, "move_timeout_s", where, 0.0, 0.0, 3600.0)
    intensity = _num(d, "lamp_intensity", where, 1.0, 0.0, 1.0)
    if intensity <= 0:
        raise _bad(where, "lamp_intensity", "must be > 0")
    return RunConfig(
        settle_s=_num(d, "settle_s", where, 0.2, 0.0, 600.0),
        n_average=_int(d, "n_average", where, 1, 1, 10_000),
        lamp_intensity=intensity,
        lamp_timeout_s=_num(d, "lamp_timeout_s", where, 120.0, 0.0, 3600.0),
        move_timeout_s=move_timeout,
        overhead_s=_num(d, "overhead_s", where, 0.005, 0.0, 60.0),
        park=park,
        estimate_every=_int(d, "estimate_every", where, 500, 0, 10_000_000),
    )


def sample_config_from_dict(d: Mapping[str, Any], where: str = "[sample]") -> SampleConfig:
    """Validate the ``[sample]`` table."""
    _unknown(d, set(SampleConfig.__dataclass_fields__), where)
    ior = d.get("ior", "")
    if isinstance(ior, int | float) and not isinstance(ior, bool):
        ior = repr(ior)
    if not isinstance(ior, str):
        raise _bad(where, "ior", f"must be a number or a string like '0.2+3.4j', not {ior!r}")
    if ior:
        from estimation.fresnel import parse_index

        try:
            parse_index(ior)
        except ValueError:
            raise _bad(
                where, "ior", f"{ior!r} is not a refractive index (finite, real part > 0)"
            ) from None
    return SampleConfig(
        name=_str(d, "name", where),
        profile=_str(d, "profile", where),
        ior=ior,
        notes=_str(d, "notes", where),
    )


def config_from_dict(
    d: Mapping[str, Any], source: str = "<config>", text: str = ""
) -> InstrumentConfig:
    """Validate a parsed config; InputError prefixed with ``source`` (the file)."""
    try:
        if not isinstance(d, Mapping):
            raise InputError("the config must be a TOML document of tables")
        extra = sorted(set(d) - set(TABLES))
        if extra:
            raise InputError(f"[{extra[0]}]: unknown table (allowed: {', '.join(TABLES)})")
        inst = _table(d, "instrument", False)
        _unknown(inst, {"name"}, "[instrument]")
        name = _str(inst, "name", "[instrument]") or "instrument"
        return InstrumentConfig(
            source=source,
            name=name,
            goniometer=GoniometerConfig.from_dict(_table(d, "goniometer", True), "[goniometer]"),
            light_source=LampConfig.from_dict(_table(d, "light_source", True), "[light_source]"),
            detector=DetectorConfig.from_dict(_table(d, "detector", True), "[detector]"),
            run=run_config_from_dict(_table(d, "run", False)),
            sample=sample_config_from_dict(_table(d, "sample", False)),
            simulator=dict(_table(d, "simulator", False)),
            text=text or dump_toml(d),
        )
    except InputError as exc:
        raise InputError(f"{source}: {exc}") from None


def parse_config(text: str, source: str = "<config>") -> InstrumentConfig:
    """Parse TOML text; a syntax error names the line."""
    try:
        d = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"{source}: not valid TOML ({exc})") from None
    return config_from_dict(d, source, text)


#: the most a TOML config may hold (issue 27: bounded reads); ours are a few KiB
CONFIG_MAX_BYTES = TOML_MAX_BYTES


def read_config_text(path: str | Path) -> str:
    """A config file's text: a regular file of at most CONFIG_MAX_BYTES (InputError), UTF-8
    (UnicodeDecodeError); OSError for a missing file or a directory."""
    return files.read_text(path, CONFIG_MAX_BYTES, "TOML config file")


def load_config(path: str | Path) -> InstrumentConfig:
    """Read and validate an instrument config file."""
    p = Path(path)
    try:
        text = read_config_text(p)
    except FileNotFoundError:
        raise InputError(f"{p}: config file not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"{p}: cannot read config file ({exc})") from None
    return parse_config(text, str(p))


# ------------------------------------------------------------------------------- comparing
def _flat(d: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, Mapping):
            out.update(_flat(v, key + "."))
        else:
            out[key] = v
    return out


def config_differences(stored_text: str, local_text: str, limit: int = 8) -> list[str]:
    """The keys in which two config TOML texts differ, one ``key: stored → local`` each (a
    missing key shows as "unset"), in key order; at most ``limit``, then "and N more".
    Text that is not TOML compares as a whole."""
    try:
        a, b = _flat(tomllib.loads(stored_text)), _flat(tomllib.loads(local_text))
    except tomllib.TOMLDecodeError:
        return [] if stored_text == local_text else ["the whole file (not TOML)"]
    keys = sorted(k for k in a.keys() | b.keys() if a.get(k, _UNSET) != b.get(k, _UNSET))
    lines = [f"{k}: {_shown(a.get(k, _UNSET))} → {_shown(b.get(k, _UNSET))}" for k in keys[:limit]]
    if len(keys) > limit:
        lines.append(f"and {len(keys) - limit} more")
    return lines


_UNSET = object()


def _shown(v: Any) -> str:
    return "unset" if v is _UNSET else toml_value(v)
