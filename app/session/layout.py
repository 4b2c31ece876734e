"""The session file layout (docs/session-format.md): names, dtypes and the one function that
creates every group and dataset, so that SWMR mode (no new objects after it starts) can follow.

Files are written with :data:`LIBVER` (the HDF5 1.10 format, the oldest SWMR can use), so that
HDF5 1.10 tools (Debian 12's ``h5dump``, ``h5stat``) read them. The NeXus side follows the
application definition ``docs/NXmicrobrdf.nxdl.xml``: the default plot is the V map
(``/entry/V_map``), the raw readings are the per-point ``/entry/data``.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from pathlib import PurePath
from typing import Any

import h5py
import numpy as np

from estimation.errors import InputError
from estimation.grid import grid_angles

#: Version of the layout this program writes; a reader refuses files with a larger one.
#: 1: libver "latest", no maps; 2: HDF5 1.10 format, V/BRDF maps, NeXus instrument, definition.
FORMAT_VERSION = 2
#: HDF5 format bounds for every file written (1.10: the oldest format SWMR works with)
LIBVER = ("v110", "v110")
DEFINITION = "NXmicrobrdf"
DEFINITION_VERSION = "1.0"
FORMAT_NAME = "microbrdf-session"
PROGRAM_NAME = "microbrdf"
CHUNK = 1024  # rows per chunk: each flush rewrites the dirty chunk of every field
LOG_CHUNK = 128
REASON_LEN = 1024
LOG_LEN = 512

#: Per-point fields of /entry/data: name → (dtype, fill value, units, description).
POINT_FIELDS: dict[str, tuple[str, Any, str, str]] = {
    "plan_index": ("<i8", -1, "1", "index of the point in the plan's canonical order"),
    "theta": ("<f8", math.nan, "deg", "commanded plane tilt"),
    "phi_i": ("<f8", math.nan, "deg", "commanded light arm angle"),
    "phi_r": ("<f8", math.nan, "deg", "commanded detector arm angle"),
    "theta_measured": ("<f8", math.nan, "deg", "measured tilt after the move"),
    "phi_i_measured": ("<f8", math.nan, "deg", "measured light arm angle after the move"),
    "phi_r_measured": ("<f8", math.nan, "deg", "measured detector arm angle after the move"),
    "signal": ("<f8", math.nan, "A", "raw mean detector current"),
    "signal_std": ("<f8", math.nan, "A", "standard deviation of the detector samples"),
    "n_average": ("<i4", 0, "1", "detector samples averaged"),
    "dark": ("<f8", math.nan, "A", "dark current to subtract from signal"),
    "lamp_output": ("<f8", math.nan, "1", "lamp output fraction when read"),
    "time": ("<f8", math.nan, "s", "Unix time of the reading"),
    "status": ("<i1", -1, "1", "0 ok, 1 detector overflow (value unusable)"),
    "range": ("<f8", math.nan, "A", "detector current range of the reading (NaN: auto range)"),
    "brdf": ("<f8", math.nan, "1/rad", "flatland BRDF"),
    "V": ("<f8", math.nan, "1", "visible facet length per unit profile width"),
}
#: what brdf and V hold, with and without an applied reference calibration
CALIBRATED_NOTE = "from signal, dark and lamp output with /entry/calibration/reference"
UNCALIBRATED_NOTE = (
    "NaN: measured without a reference calibration (microbrdf session calibrate fills it in)"
)
#: Per-point fields added after format 1 was first written: a file without them reads them as
#: their fill value (NaN range: the range was not recorded per point).
LATER_POINT_FIELDS = frozenset({"range"})
POINT_DTYPE = np.dtype([(k, v[0]) for k, v in POINT_FIELDS.items()])

ESTIMATE_FIELDS: dict[str, tuple[str, Any, str]] = {
    "point_count": ("<i8", -1, "1"),
    "time": ("<f8", math.nan, "s"),
    "theta": ("<f8", math.nan, "deg"),
    "offset": ("<i8", -1, "1"),
    "length": ("<i8", -1, "1"),
    "residual_rms": ("<f8", math.nan, "1"),
}
LOG_FIELDS: dict[str, tuple[str, Any]] = {
    "time": ("<f8", math.nan),
    "level": ("S8", b""),
    "message": (f"S{LOG_LEN}", b""),
}

PLANNED_FIELDS = ("index", "theta", "phi_i", "phi_r", "reachable", "reason")

#: /entry/adaptive (adaptive plans only): one row a decision of app/plans/adaptive.py —
#: name → (dtype, fill, units). Plane-done and stop rows have index −1 and NaN angles.
DECISION_FIELDS: dict[str, tuple[str, Any, str]] = {
    "batch": ("<i8", -1, ""),
    "index": ("<i8", -1, ""),
    "theta": ("<f8", math.nan, "deg"),
    "phi_i": ("<f8", math.nan, "deg"),
    "phi_r": ("<f8", math.nan, "deg"),
    "uncertainty": ("<f8", math.nan, "1"),
    "time": ("<f8", math.nan, "s"),
    "reason": ("S160", b"", ""),
}


def _appendable(
    group: h5py.Group, name: str, dtype: str, fill: Any, units: str = "", chunk: int = CHUNK
) -> h5py.Dataset:
    ds = group.create_dataset(
        name, shape=(0,), maxshape=(None,), chunks=(chunk,), dtype=dtype, fillvalue=fill
    )
    if units:
        ds.attrs["units"] = units
    return ds


def _fixed_string(group: h5py.Group, name: str, value: str, length: int) -> None:
    group.create_dataset(name, data=np.bytes_(encode_fixed(value, length)), dtype=f"S{length}")


def encode_fixed(value: str, length: int) -> bytes:
    """UTF-8 ``value`` cut to at most ``length`` bytes on a character boundary."""
    b = value.encode("utf-8")
    if len(b) <= length:
        return b
    return b[:length].decode("utf-8", "ignore").encode("utf-8")


def _put_attrs(obj: h5py.HLObject, attrs: Mapping[str, Any]) -> None:
    for k, v in attrs.items():
        if v is None:
            continue
        if isinstance(v, Mapping):
            v = repr(dict(v))
        try:
            obj.attrs[str(k)] = v
        except TypeError:
            obj.attrs[str(k)] = str(v)


def _ds(group: h5py.Group, name: str, data: Any, units: str = "", **attrs: Any) -> h5py.Dataset:
    """A dataset with its units (numbers) and other attributes."""
    ds = group.create_dataset(name, data=data)
    if units:
        ds.attrs["units"] = units
    for k, v in attrs.items():
        ds.attrs[k] = v
    return ds


def _group(parent: h5py.Group, name: str, nx_class: str, **attrs: Any) -> h5py.Group:
    g = parent.create_group(name)
    g.attrs["NX_class"] = nx_class
    for k, v in attrs.items():
        g.attrs[k] = v
    return g


def map_grid(step_deg: float, thetas_deg: Any) -> tuple[np.ndarray, np.ndarray] | None:
    """(phi grid in deg, plane tilts in deg) of the V/BRDF maps, or None for a plan without a
    grid (a point list: NaN step, a step that does not divide 180, or no planes)."""
    thetas = np.asarray(thetas_deg, dtype=float).ravel()
    if not (isinstance(step_deg, float | int) and math.isfinite(step_deg)) or thetas.size == 0:
        return None
    try:
        return grid_angles(float(step_deg)), thetas
    except InputError:
        return None


def map_cell(
    step_deg: float, thetas_deg: np.ndarray, theta: float, phi_i: float, phi_r: float
) -> tuple[int, int, int] | None:
    """(plane, i, j) of a point in the maps, None when it is off the grid."""
    if not (math.isfinite(theta) and math.isfinite(phi_i) and math.isfinite(phi_r)):
        return None
    k = np.flatnonzero(np.abs(np.asarray(thetas_deg) - theta) < 1e-6)
    if k.size == 0:
        return None
    qi, qr = phi_i / step_deg, phi_r / step_deg
    i, j = int(round(qi)) - 1, int(round(qr)) - 1
    n = int(round(180.0 / step_deg)) - 1
    if abs(qi - (i + 1)) > 1e-6 or abs(qr - (j + 1)) > 1e-6 or not (0 <= i < n and 0 <= j < n):
        return None
    return int(k[0]), i, j


def map_values(
    points: np.ndarray, step_deg: float, thetas_deg: np.ndarray, field: str
) -> np.ndarray:
    """(planes, n, n) grid of ``points[field]`` (mean of repeated points; NaN where none)."""
    n = int(round(180.0 / step_deg)) - 1
    S = np.zeros((len(thetas_deg), n, n))
    C = np.zeros_like(S)
    for row in points:
        cell = map_cell(step_deg, thetas_deg, float(row["theta"]), float(row["phi_i"]),
                        float(row["phi_r"]))  # fmt: skip
        v = float(row[field])
        if cell is not None and math.isfinite(v) and int(row["status"]) == 0:
            S[cell] += v
            C[cell] += 1.0
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(C > 0, S / C, np.nan)


def _config_tables(config_toml: str) -> dict[str, Any]:
    import tomllib

    try:
        return tomllib.loads(config_toml) if config_toml else {}
    except tomllib.TOMLDecodeError:
        return {}


def _instrument_groups(
    inst: h5py.Group,
    config_toml: str,
    calibration: Mapping[str, Mapping[str, Any]],
    metadata: Mapping[str, Any],
) -> None:
    """NXsource (the lamp), NXdetector (meter and acceptance), NXpositioner (the three arms)
    from the config snapshot and the reference record; the TOML stays beside as ``config``."""
    cfg = _config_tables(config_toml)
    lamp, det, run = cfg.get("light_source", {}), cfg.get("detector", {}), cfg.get("run", {})
    sim = bool(metadata.get("simulated"))
    src = _group(inst, "source", "NXsource")
    src.create_dataset("name", data="simulated lamp" if sim else "lamp")
    src.create_dataset("probe", data="visible light")
    where = lamp.get("host") or lamp.get("serial_port") or ""
    src.create_dataset(
        "description", data=f"lamp controller, Modbus {lamp.get('transport', '?')} {where}".strip()
    )
    _ds(src, "intensity_setpoint", float(run.get("lamp_intensity", math.nan)), "1",
        long_name="lamp set point, fraction of full scale")  # fmt: skip

    d = _group(inst, "detector", "NXdetector")
    d.create_dataset("description", data="picoammeter (SCPI on RS-232)")
    d.create_dataset("type", data="photodiode current")
    nplc = float(det.get("nplc", math.nan))
    line = float(det.get("line_frequency_hz", math.nan))
    _ds(d, "nplc", nplc, "1", long_name="integration time in power-line cycles")
    _ds(d, "line_frequency", line, "Hz")
    _ds(d, "count_time", nplc / line if line else math.nan, "s", long_name="integration time")
    fixed = det.get("fixed_range_a")
    d.create_dataset("range_mode", data="fixed" if fixed is not None else "auto")
    _ds(d, "range", float(fixed) if fixed is not None else math.nan, "A",
        long_name="fixed current range (NaN: auto range)")  # fmt: skip
    _ds(d, "n_average", int(run.get("n_average", 1)), "1", long_name="readings per point")
    acc = math.nan
    ref = calibration.get("reference", {})
    if "value.acceptance_deg" in ref.get("attrs", {}):
        acc = float(ref["attrs"]["value.acceptance_deg"])
    elif metadata.get("acceptance_deg") is not None:
        acc = float(metadata["acceptance_deg"])
    _ds(d, "acceptance_angle", acc, "deg", long_name="detector angular acceptance in phi_r")

    axes = cfg.get("goniometer", {}).get("axes", {})
    for arm, angle, what in (
        ("light", "phi_i", "light arm"),
        ("detector", "phi_r", "detector arm"),
        ("tilt", "theta", "sample tilt (plane theta)"),
    ):
        a = axes.get(arm, {})
        g = _group(inst, f"{arm}_arm" if arm != "tilt" else "tilt", "NXpositioner")
        g.create_dataset("name", data=angle)
        g.create_dataset("description", data=f"{what}, Dynamixel servo id {a.get('servo_id', '?')}")
        for key, name, units in (
            ("min_deg", "soft_limit_min", "deg"),
            ("max_deg", "soft_limit_max", "deg"),
            ("zero_offset_deg", "zero_offset", "deg"),
            ("velocity_deg_s", "velocity", "deg/s"),
            ("gear_ratio", "gear_ratio", "1"),
            ("direction", "direction", "1"),
        ):
            _ds(g, name, float(a.get(key, math.nan)), units)


def _sample_group(
    e: h5py.Group, sample: Mapping[str, Any], profile: Mapping[str, Any] | None
) -> None:
    smp = _group(e, "sample", "NXsample")
    sample = dict(sample)
    named = sample.pop("profile", None)
    smp.create_dataset("name", data=str(sample.pop("name", "")))
    if profile is None and isinstance(named, str) and named:
        # the profile file could not be read (a format-1 session's path on another machine):
        # its name is kept, the data cannot be
        smp.create_dataset("profile_file_name", data=PurePath(named).name)
    for k, v in sample.items():
        if isinstance(v, str | int | float | bool | np.number):
            smp.create_dataset(str(k), data=v)
        else:
            smp.create_dataset(str(k), data=repr(v))
    if profile is not None:
        g = _group(smp, "profile", "NXdata", signal="z", axes=["x"], x_indices=0)
        g.attrs["file_name"] = str(profile.get("file_name", ""))
        if profile.get("periodic") is not None:  # None: a copied file that did not say
            g.attrs["periodic"] = np.int8(bool(profile["periodic"]))
        g.attrs["description"] = "the sample's cross-section as read from its profile file"
        _ds(g, "x", np.asarray(profile["x"], dtype=float), "1",
            long_name="x (the profile file's length unit)")  # fmt: skip
        _ds(g, "z", np.asarray(profile["z"], dtype=float), "1",
            long_name="z (the profile file's length unit)")  # fmt: skip


def _process_group(e: h5py.Group, applied: list[Mapping[str, Any]]) -> None:
    """``/entry/calibration_applied`` (NXprocess): the last conversion of signal into BRDF and
    V, and the whole history as JSON."""
    last = dict(applied[-1]) if applied else {}
    g = _group(e, "calibration_applied", "NXprocess")
    g.create_dataset("program", data=PROGRAM_NAME)
    g.create_dataset("version", data=str(last.get("program_version", "")))
    g.create_dataset("date", data=str(last.get("date", "")))
    g.create_dataset("reference", data=str(last.get("reference", "")))
    g.create_dataset("dark", data=str(last.get("dark", "")))
    g.create_dataset("source", data=str(last.get("source", "")))
    g.create_dataset("history", data=json.dumps([dict(a) for a in applied], default=str))
    g["history"].attrs["format"] = "json"
    g.attrs["description"] = (
        "the calibration that converted the raw readings into brdf and V ('' everywhere: none "
        "applied); history lists every application, oldest first"
    )


def _map_group(
    e: h5py.Group, name: str, field: str, phi: np.ndarray, thetas: np.ndarray, note: str
) -> None:
    units, desc = POINT_FIELDS[field][2], POINT_FIELDS[field][3]
    g = _group(e, name, "NXdata", signal=field, axes=["theta", "phi_i", "phi_r"],
               theta_indices=0, phi_i_indices=1, phi_r_indices=2)  # fmt: skip
    n = len(phi)
    ds = g.create_dataset(
        field,
        shape=(len(thetas), n, n),
        dtype="<f8",
        fillvalue=math.nan,
        chunks=(1, min(n, 32), min(n, 32)),
    )
    ds.attrs["units"] = units
    ds.attrs["long_name"] = f"{desc} ({units})"
    ds.attrs["interpretation"] = "image"
    ds.attrs["description"] = f"{desc} on the plan's grid, per plane theta; {note}"
    _ds(g, "theta", np.asarray(thetas, dtype=float), "deg", long_name="plane tilt theta (deg)")
    _ds(g, "phi_i", np.asarray(phi, dtype=float), "deg", long_name="light arm phi_i (deg)")
    _ds(g, "phi_r", np.asarray(phi, dtype=float), "deg", long_name="detector arm phi_r (deg)")
    g.attrs["title"] = f"{desc}, theta x phi_i x phi_r"


def create_layout(
    f: h5py.File,
    *,
    program_version: str,
    start_time: str,
    plan_name: str,
    plan_toml: str,
    step_deg: float,
    thetas_deg: np.ndarray,
    planned: Mapping[str, np.ndarray],
    config_toml: str = "",
    instrument_attrs: Mapping[str, Any] | None = None,
    sample: Mapping[str, Any] | None = None,
    sample_profile: Mapping[str, Any] | None = None,
    calibration: Mapping[str, Mapping[str, Any]] | None = None,
    calibration_applied: list[Mapping[str, Any]] | None = None,
    metadata: Mapping[str, Any] | None = None,
    adaptive: bool = False,
) -> None:
    """Create every group and dataset of a session (empty appendable tables, NaN maps).
    ``adaptive``: the plan is adaptive: /entry/adaptive holds its decisions.

    ``sample_profile``: {"x", "z", "file_name"} embedded under /entry/sample/profile;
    ``calibration_applied``: the conversions applied so far (:func:`_process_group`)."""
    calibration = dict(calibration or {})
    metadata = dict(metadata or {})
    f.attrs["default"] = "entry"
    f.attrs["creator"] = PROGRAM_NAME
    f.attrs["format"] = FORMAT_NAME
    f.attrs["format_version"] = FORMAT_VERSION
    f.attrs["NX_class"] = "NXroot"
    e = f.create_group("entry")
    e.attrs["NX_class"] = "NXentry"
    grid = map_grid(step_deg, thetas_deg)
    e.attrs["default"] = "V_map" if grid is not None else "data"
    e.attrs["format_version"] = FORMAT_VERSION
    _ds(e, "definition", DEFINITION, version=DEFINITION_VERSION, URL="docs/NXmicrobrdf.nxdl.xml")
    _ds(e, "format_version", np.int32(FORMAT_VERSION), "1")
    pn = e.create_dataset("program_name", data=PROGRAM_NAME)
    pn.attrs["version"] = program_version
    e.create_dataset("title", data=plan_name)
    e.create_dataset("start_time", data=start_time)
    _fixed_string(e, "end_time", "", 40)
    _fixed_string(e, "exit_status", "running", 16)
    _fixed_string(e, "exit_reason", "", REASON_LEN)
    e.create_dataset("metadata", data=json.dumps(metadata, default=str))
    e["metadata"].attrs["format"] = "json"

    inst = _group(e, "instrument", "NXinstrument")
    inst.create_dataset("config", data=config_toml)
    inst["config"].attrs["format"] = "toml"
    inst["config"].attrs["description"] = "the instrument config snapshot the run used"
    _put_attrs(inst, instrument_attrs or {})
    _instrument_groups(inst, config_toml, calibration, metadata)

    _sample_group(e, sample or {}, sample_profile)

    plan = _group(e, "plan", "NXcollection")
    plan.create_dataset("name", data=plan_name)
    plan.create_dataset("toml", data=plan_toml)
    plan["toml"].attrs["format"] = "toml"
    plan.create_dataset("step", data=float(step_deg)).attrs["units"] = "deg"
    plan.create_dataset("theta_planes", data=np.asarray(thetas_deg, dtype=float))
    plan["theta_planes"].attrs["units"] = "deg"
    n = len(planned["index"])
    _ds(plan, "index", np.asarray(planned["index"], dtype="<i8"), "1")
    for k in ("theta", "phi_i", "phi_r"):
        plan.create_dataset(k, data=np.asarray(planned[k], dtype="<f8")).attrs["units"] = "deg"
    plan.create_dataset(
        "reachable", data=np.asarray(planned.get("reachable", np.ones(n)), dtype=bool)
    )
    reasons = list(planned.get("reason", [""] * n))
    plan.create_dataset("reason", data=np.array(reasons, dtype=object), dtype=h5py.string_dtype())

    cal = _group(e, "calibration", "NXcollection")
    for name, rec in calibration.items():
        g = _group(cal, str(name), "NXcollection")
        _put_attrs(g, rec.get("attrs", {}))
        for aname, arr in rec.get("arrays", {}).items():
            g.create_dataset(str(aname), data=np.asarray(arr))
    _process_group(e, list(calibration_applied or []))
    note = CALIBRATED_NOTE if "reference" in calibration else UNCALIBRATED_NOTE

    data = _group(e, "data", "NXdata", signal="signal", auxiliary_signals=["brdf", "V"])
    data.attrs["axes"] = ["."]
    data.attrs["title"] = "raw detector readings, one row a point in measuring order"
    for axis in ("theta", "phi_i", "phi_r"):
        data.attrs[f"{axis}_indices"] = 0
    for name, (dtype, fill, units, desc) in POINT_FIELDS.items():
        ds = _appendable(data, name, dtype, fill, units)
        ds.attrs["long_name"] = desc
        if name in ("brdf", "V"):
            ds.attrs["description"] = f"{desc}: {note}"

    if grid is not None:
        phi, thetas = grid
        _map_group(e, "V_map", "V", phi, thetas, note)
        _map_group(e, "brdf_map", "brdf", phi, thetas, note)

    est = _group(e, "estimates", "NXcollection")
    for name, (dtype, fill, units) in ESTIMATE_FIELDS.items():
        _appendable(est, name, dtype, fill, units)
    _appendable(est, "x", "<f8", math.nan, "1")
    _appendable(est, "z", "<f8", math.nan, "1")
    est.attrs["description"] = (
        "estimate k has vertices x[offset[k]:offset[k]+length[k]], z[…]; made after "
        "point_count[k] points; x and z per unit profile width"
    )

    if adaptive:
        ad = _group(e, "adaptive", "NXcollection")
        for name, (dtype, fill, units) in DECISION_FIELDS.items():
            _appendable(ad, name, dtype, fill, units, chunk=LOG_CHUNK)
        ad.attrs["description"] = (
            "the adaptive plan's decisions in order: batch, plan index (-1: a plane-done or "
            "stop row), angles, the reason, the worst vertex uncertainty (fraction of the "
            "width) when it was made; recorded before the batch is measured"
        )

    lg = _group(e, "log", "NXcollection")
    for name, (dtype, fill) in LOG_FIELDS.items():
        _appendable(lg, name, dtype, fill, "s" if name == "time" else "", chunk=LOG_CHUNK)
