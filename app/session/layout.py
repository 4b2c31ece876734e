"""The session file layout (docs/session-format.md): names, dtypes and the one function that
creates every group and dataset, so that SWMR mode (no new objects after it starts) can follow.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from typing import Any

import h5py
import numpy as np

#: Version of the layout this program writes; a reader refuses files with a larger one.
FORMAT_VERSION = 1
FORMAT_NAME = "microbrdf-session"
PROGRAM_NAME = "microbrdf"
CHUNK = 1024  # rows per chunk: each flush rewrites the dirty chunk of every field
LOG_CHUNK = 128
REASON_LEN = 1024
LOG_LEN = 512

#: Per-point fields of /entry/data: name → (dtype, fill value, units, description).
POINT_FIELDS: dict[str, tuple[str, Any, str, str]] = {
    "plan_index": ("<i8", -1, "", "index of the point in the plan's canonical order"),
    "theta": ("<f8", math.nan, "deg", "commanded plane tilt"),
    "phi_i": ("<f8", math.nan, "deg", "commanded light arm angle"),
    "phi_r": ("<f8", math.nan, "deg", "commanded detector arm angle"),
    "theta_measured": ("<f8", math.nan, "deg", "measured tilt after the move"),
    "phi_i_measured": ("<f8", math.nan, "deg", "measured light arm angle after the move"),
    "phi_r_measured": ("<f8", math.nan, "deg", "measured detector arm angle after the move"),
    "signal": ("<f8", math.nan, "A", "raw mean detector current"),
    "signal_std": ("<f8", math.nan, "A", "standard deviation of the detector samples"),
    "n_average": ("<i4", 0, "", "detector samples averaged"),
    "dark": ("<f8", math.nan, "A", "dark current to subtract from signal"),
    "lamp_output": ("<f8", math.nan, "", "lamp output fraction when read"),
    "time": ("<f8", math.nan, "s", "Unix time of the reading"),
    "status": ("<i1", -1, "", "0 ok, 1 detector overflow (value unusable)"),
    "brdf": ("<f8", math.nan, "1/rad", "flatland BRDF (NaN until calibrated)"),
    "V": ("<f8", math.nan, "", "visible facet measure (NaN until calibrated)"),
}
POINT_DTYPE = np.dtype([(k, v[0]) for k, v in POINT_FIELDS.items()])

ESTIMATE_FIELDS: dict[str, tuple[str, Any, str]] = {
    "point_count": ("<i8", -1, ""),
    "time": ("<f8", math.nan, "s"),
    "theta": ("<f8", math.nan, "deg"),
    "offset": ("<i8", -1, ""),
    "length": ("<i8", -1, ""),
    "residual_rms": ("<f8", math.nan, ""),
}
LOG_FIELDS: dict[str, tuple[str, Any]] = {
    "time": ("<f8", math.nan),
    "level": ("S8", b""),
    "message": (f"S{LOG_LEN}", b""),
}

PLANNED_FIELDS = ("index", "theta", "phi_i", "phi_r", "reachable", "reason")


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
    calibration: Mapping[str, Mapping[str, Any]] | None = None,
    metadata: Mapping[str, Any] | None = None,
) -> None:
    """Create every group and dataset of a session (empty appendable tables)."""
    f.attrs["default"] = "entry"
    f.attrs["creator"] = PROGRAM_NAME
    f.attrs["format"] = FORMAT_NAME
    f.attrs["format_version"] = FORMAT_VERSION
    e = f.create_group("entry")
    e.attrs["NX_class"] = "NXentry"
    e.attrs["default"] = "data"
    e.attrs["format_version"] = FORMAT_VERSION
    e.create_dataset("format_version", data=np.int32(FORMAT_VERSION))
    pn = e.create_dataset("program_name", data=PROGRAM_NAME)
    pn.attrs["version"] = program_version
    e.create_dataset("title", data=plan_name)
    e.create_dataset("start_time", data=start_time)
    _fixed_string(e, "end_time", "", 40)
    _fixed_string(e, "exit_status", "running", 16)
    _fixed_string(e, "exit_reason", "", REASON_LEN)
    e.create_dataset("metadata", data=json.dumps(dict(metadata or {}), default=str))
    e["metadata"].attrs["format"] = "json"

    inst = e.create_group("instrument")
    inst.attrs["NX_class"] = "NXinstrument"
    inst.create_dataset("config", data=config_toml)
    inst["config"].attrs["format"] = "toml"
    _put_attrs(inst, instrument_attrs or {})

    smp = e.create_group("sample")
    smp.attrs["NX_class"] = "NXsample"
    sample = dict(sample or {})
    smp.create_dataset("name", data=str(sample.pop("name", "")))
    for k, v in sample.items():
        if isinstance(v, str | int | float | bool | np.number):
            smp.create_dataset(str(k), data=v)
        else:
            smp.create_dataset(str(k), data=repr(v))

    plan = e.create_group("plan")
    plan.attrs["NX_class"] = "NXcollection"
    plan.create_dataset("name", data=plan_name)
    plan.create_dataset("toml", data=plan_toml)
    plan["toml"].attrs["format"] = "toml"
    plan.create_dataset("step", data=float(step_deg)).attrs["units"] = "deg"
    plan.create_dataset("theta_planes", data=np.asarray(thetas_deg, dtype=float))
    plan["theta_planes"].attrs["units"] = "deg"
    n = len(planned["index"])
    plan.create_dataset("index", data=np.asarray(planned["index"], dtype="<i8"))
    for k in ("theta", "phi_i", "phi_r"):
        plan.create_dataset(k, data=np.asarray(planned[k], dtype="<f8")).attrs["units"] = "deg"
    plan.create_dataset(
        "reachable", data=np.asarray(planned.get("reachable", np.ones(n)), dtype=bool)
    )
    reasons = list(planned.get("reason", [""] * n))
    plan.create_dataset("reason", data=np.array(reasons, dtype=object), dtype=h5py.string_dtype())

    cal = e.create_group("calibration")
    cal.attrs["NX_class"] = "NXcollection"
    for name, rec in (calibration or {}).items():
        g = cal.create_group(str(name))
        g.attrs["NX_class"] = "NXcollection"
        _put_attrs(g, rec.get("attrs", {}))
        for aname, arr in rec.get("arrays", {}).items():
            g.create_dataset(str(aname), data=np.asarray(arr))

    data = e.create_group("data")
    data.attrs["NX_class"] = "NXdata"
    data.attrs["signal"] = "signal"
    data.attrs["auxiliary_signals"] = ["brdf", "V"]
    data.attrs["axes"] = ["phi_i", "phi_r"]
    data.attrs["phi_i_indices"] = 0
    data.attrs["phi_r_indices"] = 0
    for name, (dtype, fill, units, desc) in POINT_FIELDS.items():
        ds = _appendable(data, name, dtype, fill, units)
        ds.attrs["long_name"] = desc

    est = e.create_group("estimates")
    est.attrs["NX_class"] = "NXcollection"
    for name, (dtype, fill, units) in ESTIMATE_FIELDS.items():
        _appendable(est, name, dtype, fill, units)
    _appendable(est, "x", "<f8", math.nan)
    _appendable(est, "z", "<f8", math.nan)
    est.attrs["description"] = (
        "estimate k has vertices x[offset[k]:offset[k]+length[k]], z[…]; made after "
        "point_count[k] points"
    )

    lg = e.create_group("log")
    lg.attrs["NX_class"] = "NXcollection"
    for name, (dtype, fill) in LOG_FIELDS.items():
        _appendable(lg, name, dtype, fill, "s" if name == "time" else "", chunk=LOG_CHUNK)
