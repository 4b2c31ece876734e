"""Reading session files: :func:`read_session` (whole file, strict) and :class:`SessionTail`
(follow a file while a writer appends, SWMR).

Files are opened read-only with ``swmr=True``: that reads a file being written, and also one
whose writer was killed (its consistency flags are still set, which refuses every other open).
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from app.documents import STATUS_OVERFLOW
from app.session.layout import (
    FORMAT_VERSION,
    LATER_POINT_FIELDS,
    LIBVER,
    POINT_DTYPE,
    POINT_FIELDS,
)
from app.session.lock import clear_stale_lock, lock_holder
from app.session.superblock import read_superblock
from common import files
from estimation.errors import InputError


@dataclass
class EstimateRecord:
    """One stored live estimate: made after ``point_count`` points, plane ``theta_deg``."""

    point_count: int
    time: float
    theta_deg: float
    x: np.ndarray
    z: np.ndarray
    residual_rms: float


@dataclass
class Session:
    """A session file's contents. ``points`` is a structured array of
    :data:`app.session.layout.POINT_DTYPE` (one row a measured point, in measuring order);
    ``planned`` holds the plan's points (index, theta, phi_i, phi_r, reachable, reason)."""

    path: str
    format_version: int
    program_name: str = ""
    program_version: str = ""
    title: str = ""
    start_time: str = ""
    end_time: str = ""
    exit_status: str = ""
    exit_reason: str = ""
    plan_name: str = ""
    plan_toml: str = ""
    config_toml: str = ""
    step_deg: float = math.nan
    thetas_deg: tuple[float, ...] = ()
    metadata: dict[str, Any] = field(default_factory=dict)
    sample: dict[str, Any] = field(default_factory=dict)
    #: the sample's profile embedded in the file ({"x", "z", "file_name"}), None if absent
    sample_profile: dict[str, Any] | None = None
    instrument_attrs: dict[str, Any] = field(default_factory=dict)
    calibration: dict[str, dict[str, Any]] = field(default_factory=dict)
    #: conversions of the raw readings into brdf and V, oldest first (date, program_version,
    #: source, reference, dark: see app.session.writer.applied_record)
    calibration_applied: list[dict[str, Any]] = field(default_factory=list)
    planned: dict[str, np.ndarray] = field(default_factory=dict)
    points: np.ndarray = field(default_factory=lambda: np.empty(0, POINT_DTYPE))
    log: list[tuple[float, str, str]] = field(default_factory=list)
    estimates: list[EstimateRecord] = field(default_factory=list)
    #: an adaptive plan's decisions (rows of app.session.layout.DECISION_FIELDS), None when
    #: the session has no /entry/adaptive
    decisions: np.ndarray | None = None
    #: problems met while reading leniently (recovery); empty for a sound file
    notes: list[str] = field(default_factory=list)

    @property
    def planned_count(self) -> int:
        return len(self.planned.get("index", ()))

    @property
    def completed(self) -> np.ndarray:
        """Sorted unique plan indices that have a stored point."""
        return np.unique(self.points["plan_index"])

    @property
    def duplicates(self) -> int:
        """Stored points whose plan index was already stored (0 in a sound session)."""
        return int(len(self.points) - len(self.completed))

    @property
    def closed(self) -> bool:
        """False when the writer is still writing or was killed (status still ``running``)."""
        return self.exit_status not in ("", "running")


def _text(v: Any) -> str:
    if isinstance(v, np.ndarray):
        v = v[()]
    if isinstance(v, bytes | np.bytes_):
        return bytes(v).decode("utf-8", "replace")
    return str(v)


class SessionLeftOpen(InputError):
    """The file's consistency flags say a writer had it open and never closed it (a crash or a
    kill outside SWMR mode): only a recovered copy can be read."""


def check_session_file(p: Path) -> None:
    """A session must be a regular file (issue 27): HDF5 on a symlink to /dev/zero or a FIFO
    would read forever (a FIFO's open would wait for a writer)."""
    try:
        files.check_regular(p, "session file")
    except FileNotFoundError:
        raise InputError(f"{p}: session file not found") from None
    except IsADirectoryError:
        raise InputError(f"{p}: is a directory, not a session file") from None
    except OSError as exc:
        raise InputError(f"{p}: cannot read session file ({exc.strerror or exc})") from None


def open_session_file(path: str | Path, swmr: bool | None = None) -> h5py.File:
    """Open read-only; a file that HDF5 cannot open → InputError naming it. ``swmr`` None: as a
    SWMR reader only if the file is open for writing (or its writer was killed), since a SWMR
    reader retries checksum failures at length while a plain reader fails fast."""
    p = Path(path)
    if not p.exists():
        raise InputError(f"{p}: session file not found")
    if p.is_dir():
        raise InputError(f"{p}: is a directory, not a session file")
    check_session_file(p)
    sb = None
    try:
        sb = read_superblock(p)
    except OSError as exc:
        raise InputError(f"{p}: cannot read session file ({exc.strerror or exc})") from None
    if swmr is None:
        swmr = sb is None or sb.flags != 0
    try:
        return h5py.File(p, "r", libver=LIBVER, swmr=swmr)
    except OSError as exc:
        if sb is not None and sb.flags != 0:
            holder = lock_holder(p)
            if holder is not None:
                raise InputError(
                    f"{p}: being written by another process (PID {holder}) outside SWMR mode; "
                    "read it when that run has ended"
                ) from None
            raise SessionLeftOpen(
                f"{p}: left open by a writer that stopped without closing it (crash or kill); "
                f"`microbrdf recover {p}` copies its points into a new file "
                f"(`microbrdf acquire --resume {p}` recovers and completes it)"
            ) from None
        detail = str(exc).split("(", 1)[0].strip() or "unreadable"
        size = p.stat().st_size
        raise InputError(
            f"{p}: not a readable session file ({detail}; {size} bytes): truncated or damaged? "
            f"`microbrdf recover {p}` copies what it can read into a new file"
        ) from None


def _check_not_truncated(p: Path) -> None:
    """A file shorter than the end address in its superblock lost its tail."""
    if not p.exists():
        return
    check_session_file(p)
    for attempt in range(2):
        sb = read_superblock(p)
        eof = sb.eof if sb is not None else None
        size = p.stat().st_size
        if eof is None or size >= eof:
            return
        if attempt == 0:
            time.sleep(0.05)  # a live writer may be extending the file right now
    raise InputError(
        f"{p}: truncated session file ({size} of {eof} bytes); `microbrdf recover {p}` copies "
        "every readable point into a new file"
    )


def check_version(f: h5py.File, path: str | Path) -> int:
    if "entry" not in f:
        raise InputError(f"{path}: not a microbrdf session file (no /entry group)")
    v = f["entry"].attrs.get("format_version", f.attrs.get("format_version"))
    if v is None:
        raise InputError(f"{path}: not a microbrdf session file (no format_version)")
    v = int(v)
    if v > FORMAT_VERSION:
        raise InputError(
            f"{path}: session format version {v} is newer than this program reads "
            f"({FORMAT_VERSION}); upgrade microbrdf"
        )
    if v < 1:
        raise InputError(f"{path}: invalid session format version {v}")
    return v


def read_session(path: str | Path) -> Session:
    """Read a whole session; a damaged file → InputError naming it (see recover_session)."""
    if Path(path).is_dir():
        raise InputError(f"{path}: is a directory, not a session file")
    clear_stale_lock(path)  # one a killed writer left: the lock file exists only while held
    _check_not_truncated(Path(path))
    f = open_session_file(path)
    try:
        version = check_version(f, path)
        try:
            return _read(f, str(path), version, lenient=False)
        except InputError:
            raise
        except Exception as exc:  # h5py raises OSError/KeyError/ValueError on damage
            raise InputError(
                f"{path}: damaged session file ({type(exc).__name__}: "
                f"{str(exc).splitlines()[0] if str(exc) else 'unreadable'}); "
                f"`microbrdf recover {path}` copies every readable point into a new file"
            ) from None
    finally:
        f.close()


def _read(f: h5py.File, path: str, version: int, lenient: bool) -> Session:
    s = Session(path=path, format_version=version)
    e = f["entry"]

    def get(fn, what: str, default=None):
        if not lenient:
            return fn()
        try:
            return fn()
        except Exception as exc:
            s.notes.append(f"{what}: {type(exc).__name__}: {exc}")
            return default

    s.program_name = get(lambda: _text(e["program_name"][()]), "program_name", "")
    s.program_version = get(
        lambda: _text(e["program_name"].attrs.get("version", "")), "program version", ""
    )
    s.title = get(lambda: _text(e["title"][()]), "title", "")
    s.start_time = get(lambda: _text(e["start_time"][()]), "start_time", "")
    s.end_time = get(lambda: _text(e["end_time"][()]), "end_time", "")
    s.exit_status = get(lambda: _text(e["exit_status"][()]), "exit_status", "")
    s.exit_reason = get(lambda: _text(e["exit_reason"][()]), "exit_reason", "")
    s.metadata = get(
        lambda: json.loads(_text(e["metadata"][()])) if "metadata" in e else {}, "metadata", {}
    )
    s.config_toml = get(lambda: _text(e["instrument/config"][()]), "instrument/config", "")
    s.instrument_attrs = get(
        lambda: {k: _py(v) for k, v in e["instrument"].attrs.items() if k != "NX_class"},
        "instrument attrs",
        {},
    )
    s.sample = get(lambda: _read_sample(e["sample"], s), "sample", {})
    s.plan_name = get(lambda: _text(e["plan/name"][()]), "plan/name", "")
    s.plan_toml = get(lambda: _text(e["plan/toml"][()]), "plan/toml", "")
    s.step_deg = get(lambda: float(e["plan/step"][()]), "plan/step", math.nan)
    s.thetas_deg = get(
        lambda: tuple(float(t) for t in e["plan/theta_planes"][()]), "plan/theta_planes", ()
    )

    def planned():
        g = e["plan"]
        out = {k: g[k][()] for k in ("index", "theta", "phi_i", "phi_r", "reachable")}
        out["reason"] = np.array([_text(r) for r in g["reason"][()]], dtype=object)
        return out

    s.planned = get(planned, "plan table", {})
    s.calibration = get(lambda: _read_calibration(e["calibration"]), "calibration", {})
    s.calibration_applied = get(lambda: _read_applied(e, s), "calibration_applied", [])
    if lenient:
        s.points = _read_points_lenient(e["data"], s)
    else:
        s.points = _read_points(e["data"])
    s.log = get(lambda: _read_log(e["log"]), "log", [])
    s.estimates = get(lambda: _read_estimates(e["estimates"]), "estimates", [])
    if "adaptive" in e:
        s.decisions = get(lambda: read_decisions(e["adaptive"]), "adaptive decisions", None)
    return s


def read_decisions(g: h5py.Group) -> np.ndarray:
    """/entry/adaptive as a structured array (rows of DECISION_FIELDS, in order)."""
    from app.session.layout import DECISION_FIELDS

    n = min(g[k].shape[0] for k in DECISION_FIELDS)
    dt = np.dtype([(k, v[0]) for k, v in DECISION_FIELDS.items()])
    out = np.zeros(n, dt)
    for k in DECISION_FIELDS:
        out[k] = g[k][:n]
    return out


def _py(v: Any) -> Any:
    if isinstance(v, bytes | np.bytes_ | str):
        return _text(v)
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, np.ndarray):
        return v.tolist()
    return v


def _read_sample(g: h5py.Group, s: Session) -> dict[str, Any]:
    """Scalars of /entry/sample; the embedded profile (format 2) goes to ``s.sample_profile``
    and its file name to ``sample["profile"]`` (format 1 stored the path there)."""
    out: dict[str, Any] = {}
    for k, v in g.items():
        if isinstance(v, h5py.Group):
            if k == "profile" and "x" in v and "z" in v:
                name = _text(v.attrs.get("file_name", ""))
                periodic = v.attrs.get("periodic")  # absent before it was stored: unknown
                s.sample_profile = {
                    "x": v["x"][()], "z": v["z"][()], "file_name": name,
                    "periodic": None if periodic is None else bool(periodic),
                }  # fmt: skip
                out["profile"] = name
            continue
        if k == "profile_file_name":  # the profile's data could not be embedded, only its name
            out.setdefault("profile", _text(v[()]))
            continue
        out[k] = _py(v[()])
    return out


def _read_applied(e: h5py.Group, s: Session) -> list[dict[str, Any]]:
    """The calibration history; for a format-1 file with a reference record, the acquisition
    itself (the only way such a file got its BRDF and V)."""
    if "calibration_applied" in e:
        return list(json.loads(_text(e["calibration_applied/history"][()])))
    ref = s.calibration.get("reference")
    if ref is None:
        return []
    dark = s.calibration.get("dark", {}).get("attrs", {})
    return [
        {
            "date": s.start_time,
            "program_version": s.program_version,
            "source": "acquisition",
            "reference": str(ref["attrs"].get("created", "")),
            "dark": str(dark.get("created", "")),
        }
    ]


def _read_calibration(g: h5py.Group) -> dict[str, dict[str, Any]]:
    out = {}
    for name, sub in g.items():
        out[name] = {
            "attrs": {k: _py(v) for k, v in sub.attrs.items() if k != "NX_class"},
            "arrays": {k: ds[()] for k, ds in sub.items()},
        }
    return out


def _valid_rows(cols: dict[str, np.ndarray]) -> np.ndarray:
    """Rows that were fully written (fill values mark a row the writer had not finished)."""
    ok = cols["plan_index"] >= 0
    for k in ("time", "phi_i", "phi_r"):
        ok &= np.isfinite(cols[k])
    ok &= cols["status"] >= 0
    # an overflowed reading is stored as NaN with status 1: a measured point, kept as such
    ok &= np.isfinite(cols["signal"]) | (cols["status"] == STATUS_OVERFLOW)
    # zeros (a lost region of a truncated file read back padded) are no measurement either
    ok &= (cols["time"] > 0) & (cols["n_average"] >= 1)
    for k in ("phi_i", "phi_r"):
        ok &= (cols[k] > 0) & (cols[k] < 180)
    return ok


def _assemble(cols: dict[str, np.ndarray]) -> np.ndarray:
    n = min(len(c) for c in cols.values()) if cols else 0
    cols = {k: v[:n] for k, v in cols.items()}
    ok = _valid_rows(cols)
    out = np.empty(int(ok.sum()), dtype=POINT_DTYPE)
    for k in POINT_FIELDS:
        out[k] = cols[k][ok]
    return out


def _column(g: h5py.Group, k: str, n: int | None = None) -> np.ndarray:
    """Column ``k`` of /entry/data; a later field an older file lacks is its fill value."""
    if k in LATER_POINT_FIELDS and k not in g:
        dtype, fill = POINT_FIELDS[k][:2]
        size = g["plan_index"].shape[0] if n is None else n
        return np.full(size, fill, dtype=dtype)
    return g[k][()]


def _read_points(g: h5py.Group) -> np.ndarray:
    return _assemble({k: _column(g, k) for k in POINT_FIELDS})


def _read_points_lenient(g: h5py.Group, s: Session) -> np.ndarray:
    """Read each field chunk by chunk; unreadable chunks become fill values (rows dropped)."""
    cols: dict[str, np.ndarray] = {}
    later: list[str] = []
    for k, (dtype, fill, _, _) in POINT_FIELDS.items():
        if k in LATER_POINT_FIELDS and k not in g:
            later.append(k)
            continue
        try:
            ds = g[k]
            n = ds.shape[0]
        except Exception as exc:
            s.notes.append(f"data/{k}: {type(exc).__name__}: {exc}")
            cols[k] = np.empty(0, dtype)
            continue
        arr = np.full(n, fill, dtype=dtype)
        step = ds.chunks[0] if ds.chunks else n or 1
        for a in range(0, n, step):
            try:
                arr[a : a + step] = ds[a : a + step]
            except Exception as exc:
                s.notes.append(f"data/{k}[{a}:{a + step}]: {type(exc).__name__}")
        cols[k] = arr
    n_rows = max((len(c) for c in cols.values()), default=0)
    for k in later:
        cols[k] = np.full(n_rows, POINT_FIELDS[k][1], dtype=POINT_FIELDS[k][0])
    pts = _assemble(cols)
    if s.planned_count:
        pts = pts[pts["plan_index"] < s.planned_count]
    return pts


def _read_log(g: h5py.Group) -> list[tuple[float, str, str]]:
    t = g["time"][()]
    lv = g["level"][()]
    msg = g["message"][()]
    n = min(len(t), len(lv), len(msg))
    return [(float(t[i]), _text(lv[i]), _text(msg[i])) for i in range(n) if np.isfinite(t[i])]


def _read_estimates(g: h5py.Group) -> list[EstimateRecord]:
    cols = {
        k: g[k][()] for k in ("point_count", "time", "theta", "offset", "length", "residual_rms")
    }
    x, z = g["x"][()], g["z"][()]
    n = min(len(c) for c in cols.values())
    out = []
    for i in range(n):
        o, ln = int(cols["offset"][i]), int(cols["length"][i])
        if o < 0 or ln < 0 or o + ln > min(len(x), len(z)):
            continue
        out.append(
            EstimateRecord(
                int(cols["point_count"][i]),
                float(cols["time"][i]),
                float(cols["theta"][i]),
                x[o : o + ln].copy(),
                z[o : o + ln].copy(),
                float(cols["residual_rms"][i]),
            )
        )
    return out


class SessionTail:
    """Follow a session while it is written: ``poll()`` returns the points added since the last
    call (SWMR ``refresh``). Close it (or use ``with``) when done."""

    def __init__(self, path: str | Path) -> None:
        self.path = str(path)
        self._f = open_session_file(path, swmr=True)
        check_version(self._f, path)
        self._g = self._f["entry/data"]
        self._ds = {k: self._g[k] for k in POINT_FIELDS if k in self._g}
        self._later = [k for k in POINT_FIELDS if k not in self._ds]  # an older file's
        self._n = 0
        self._adaptive = self._f["entry/adaptive"] if "entry/adaptive" in self._f else None
        self._n_decisions = 0

    def poll(self) -> np.ndarray:
        for ds in self._ds.values():
            ds.refresh()
        n = min(ds.shape[0] for ds in self._ds.values())
        if n <= self._n:
            return np.empty(0, POINT_DTYPE)
        cols = {k: ds[self._n : n] for k, ds in self._ds.items()}
        for k in self._later:
            cols[k] = np.full(n - self._n, POINT_FIELDS[k][1], dtype=POINT_FIELDS[k][0])
        pts = _assemble(cols)
        # a row may be extended but not yet filled: stop before the first incomplete row
        ok = _valid_rows({k: c for k, c in cols.items()})
        first_bad = int(np.argmin(ok)) if not ok.all() else len(ok)
        self._n += first_bad
        return pts[:first_bad]

    def poll_decisions(self) -> np.ndarray | None:
        """An adaptive session's whole decision table (as :func:`read_decisions`, complete
        rows only) when rows were added since the last call; None when none were (or the
        session is not adaptive)."""
        if self._adaptive is None:
            return None
        from app.session.layout import DECISION_FIELDS

        for k in DECISION_FIELDS:
            self._adaptive[k].refresh()
        if min(self._adaptive[k].shape[0] for k in DECISION_FIELDS) <= self._n_decisions:
            return None  # nothing new: the table is not read again every poll
        table = read_decisions(self._adaptive)
        ok = (table["batch"] >= 0) & np.isfinite(table["time"]) & (table["reason"] != b"")
        n = int(np.argmin(ok)) if not ok.all() else len(ok)
        if n <= self._n_decisions:
            return None
        self._n_decisions = n
        return table[:n]

    def close(self) -> None:
        self._f.close()

    def __enter__(self) -> SessionTail:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
