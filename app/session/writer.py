"""Writing session files: :class:`SessionWriter`, a critical subscriber of the run engine.

Every group and dataset is created before SWMR mode starts (it forbids new objects); points,
log lines and estimates are appended to resizable chunked datasets and the file is flushed after
every point, before the engine shows the point to anyone else. A SWMR writer keeps the file
consistent at every moment, so kill -9 leaves a file that opens with every flushed point.
"""

from __future__ import annotations

import errno
import json
import os
import secrets
import shutil
import time
from collections.abc import Mapping
from datetime import UTC, datetime
from glob import escape as glob_escape
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from app import __version__
from app.documents import (
    DecisionDoc,
    DocumentRouter,
    EstimateDoc,
    LogDoc,
    PointDoc,
    StartDoc,
    StopDoc,
)
from app.plans.check import Limits, point_reasons
from app.plans.model import Plan
from app.session.layout import (
    DECISION_FIELDS,
    LIBVER,
    LOG_LEN,
    POINT_FIELDS,
    REASON_LEN,
    create_layout,
    encode_fixed,
    map_cell,
    map_grid,
    map_values,
)
from app.session.lock import SessionLock
from app.session.reader import Session, read_session
from common.atomic import describe, fsync_dir, fsync_file
from estimation.errors import InputError

_DEFAULT_LIMITS = Limits()

#: Points are refused (a safe stop) when less than this is free on the session's disk.
DEFAULT_MIN_FREE_BYTES = 32 * 1024 * 1024


def iso_time(t: float | None = None) -> str:
    """ISO 8601 local time with offset, seconds precision."""
    t = time.time() if t is None else t
    return datetime.fromtimestamp(t, tz=UTC).astimezone().isoformat(timespec="seconds")


def profile_record(path: str | Path) -> dict[str, Any] | None:
    """The profile file at ``path`` as data to embed ({"x", "z", "periodic", "file_name"});
    None when it cannot be read (the session then names the file only)."""
    from estimation.csvio import read_profile

    try:
        prof = read_profile(path)
    except (InputError, OSError):
        return None
    return {"x": np.asarray(prof.x, float), "z": np.asarray(prof.z, float),
            "periodic": bool(prof.periodic), "file_name": Path(path).name}  # fmt: skip


def applied_record(
    calibration: Mapping[str, Mapping[str, Any]], source: str, t: float | None = None
) -> dict[str, Any]:
    """One entry of ``/entry/calibration_applied/history``: when, by which program version,
    from where, and which reference and dark records (by their creation times)."""

    def created(name: str) -> str:
        return str(calibration.get(name, {}).get("attrs", {}).get("created", ""))

    return {
        "date": iso_time(t),
        "program_version": __version__,
        "source": source,
        "reference": created("reference"),
        "dark": created("dark"),
    }


def planned_table(plan: Plan, limits: Limits | None) -> dict[str, np.ndarray]:
    """The plan's points with reachability under ``limits`` (all reachable when None)."""
    t = plan.table()
    reasons = ["; ".join(point_reasons(p, limits)) if limits else "" for p in plan.points]
    return {
        "index": t["index"],
        "theta": t["theta_deg"],
        "phi_i": t["phi_i_deg"],
        "phi_r": t["phi_r_deg"],
        "reachable": np.array([not r for r in reasons], dtype=bool),
        "reason": np.array(reasons, dtype=object),
    }


class SessionWriter(DocumentRouter):
    """Appends a run's documents to a session file. Make one with :meth:`create` or
    :meth:`resume`; subscribe it with ``engine.subscribe(writer, critical=True)``."""

    def __init__(
        self,
        f: h5py.File,
        path: Path,
        completed: set[int],
        n_points: int,
        lock: SessionLock | None = None,
    ) -> None:
        self.f = f
        self.path = path
        #: the session's one-writer lock, released when the writer closes
        self.lock = lock
        self._completed = completed
        self._n = n_points
        self._bind()
        self._closed = False
        self.broken: BaseException | None = None
        #: free bytes the disk must keep; below that, points are refused (OSError ENOSPC)
        self.min_free_bytes = DEFAULT_MIN_FREE_BYTES

    def _bind(self) -> None:
        """The datasets the writer appends to, from the open file ``self.f``."""
        e = self.f["entry"]
        self._data = {k: e["data"][k] for k in POINT_FIELDS}
        self._order = [k for k in POINT_FIELDS if k != "plan_index"] + ["plan_index"]
        self._log = {k: e["log"][k] for k in ("time", "level", "message")}
        self._est = {k: e["estimates"][k] for k in e["estimates"]}
        self._maps = {k: e[f"{k}_map"][k] for k in ("V", "brdf") if f"{k}_map" in e}
        self._step = float(e["plan/step"][()])
        self._grid = map_grid(self._step, e["plan/theta_planes"][()])
        self._status = e["exit_status"]
        self._reason = e["exit_reason"]
        self._end = e["end_time"]
        self._n_log = self._log["time"].shape[0]
        self._n_est = self._est["point_count"].shape[0]
        self._n_xz = self._est["x"].shape[0]
        self._dec = {k: e["adaptive"][k] for k in DECISION_FIELDS} if "adaptive" in e else None
        self._n_dec = 0 if self._dec is None else min(d.shape[0] for d in self._dec.values())

    # ------------------------------------------------------------ construction
    @classmethod
    def create(
        cls,
        path: str | Path,
        plan: Plan,
        *,
        limits: Limits | None = _DEFAULT_LIMITS,
        config_toml: str = "",
        instrument_attrs: Mapping[str, Any] | None = None,
        sample: Mapping[str, Any] | None = None,
        calibration: Mapping[str, Mapping[str, Any]] | None = None,
        metadata: Mapping[str, Any] | None = None,
        overwrite: bool = False,
        lock: SessionLock | None = None,
    ) -> SessionWriter:
        """A new session file for ``plan``. An existing file is refused unless ``overwrite``.
        ``limits`` decide the planned table's ``reachable``/``reason`` columns (None: all
        marked reachable); ``calibration``: name → {"attrs": {...}, "arrays": {...}} (with a
        ``reference``, the points' brdf and V are recorded as converted at acquisition);
        ``sample["profile"]``: the profile file, embedded as data under its file name.
        ``lock``: the session's lock taken earlier (else it is taken here, before the file is
        touched; :class:`SessionBusy` when another process writes it)."""
        p = Path(path)
        lock = lock if lock is not None and lock.held else SessionLock.acquire(p)
        try:
            return cls._create(
                p, plan, limits, config_toml, instrument_attrs, sample, calibration, metadata,
                overwrite, lock,
            )  # fmt: skip
        except BaseException:
            lock.release()
            raise

    @classmethod
    def _create(
        cls, p, plan, limits, config_toml, instrument_attrs, sample, calibration, metadata,
        overwrite, lock,
    ) -> SessionWriter:  # fmt: skip
        sample = dict(sample or {})
        profile = None
        if isinstance(sample.get("profile"), str | Path) and sample["profile"]:
            profile = profile_record(sample["profile"])
            sample["profile"] = Path(sample["profile"]).name
        calibration = dict(calibration or {})
        applied = [applied_record(calibration, "acquisition")] if "reference" in calibration else []
        exists = f"{p}: session file exists (resume it or choose another name)"
        if p.exists() and not overwrite:
            raise InputError(exists)
        # born complete (issue 27): the whole layout is written, closed and fsynced under a
        # temporary name, and only then does SESSION.h5 appear, by a rename; a kill at any
        # moment leaves either no session or one that every command opens
        for stale in p.parent.glob(f".{glob_escape(p.name)}.*.creating"):
            stale.unlink(missing_ok=True)  # a creator killed before the rename (we hold the lock)
        tmp = p.with_name(f".{p.name}.{os.getpid()}-{secrets.token_hex(4)}.creating")
        try:
            f = h5py.File(tmp, "w-", libver=LIBVER)
        except OSError as exc:
            raise InputError(f"{p}: cannot create session file ({describe(exc)})") from None
        try:
            create_layout(
                f,
                program_version=__version__,
                start_time=iso_time(),
                plan_name=plan.name,
                plan_toml=plan.to_toml(),
                step_deg=plan.step_deg,
                thetas_deg=np.array(plan.thetas_deg),
                planned=planned_table(plan, limits),
                config_toml=config_toml,
                instrument_attrs=instrument_attrs,
                sample=sample,
                sample_profile=profile,
                calibration=calibration,
                calibration_applied=applied,
                metadata=metadata,
                adaptive=plan.adaptive is not None,
            )
            f.close()
            fsync_file(tmp)
            _publish(tmp, p, overwrite, exists)
        except BaseException:
            try:
                f.close()
            except Exception:  # noqa: BLE001 - closed already, or broken
                pass
            tmp.unlink(missing_ok=True)
            raise
        f = _open_swmr_write(p)  # a kill from here on leaves a file every reader opens
        w = cls(f, p, set(), 0, lock)
        w.start_swmr()
        return w

    @classmethod
    def resume(
        cls, path: str | Path, plan: Plan, *, lock: SessionLock | None = None
    ) -> SessionWriter:
        """Reopen ``path`` to add the points of ``plan`` still missing. The file is first
        rewritten into a clean copy (a killed writer leaves flags that forbid appending) and
        replaced atomically; the same plan is required. The session's lock (``lock``, or taken
        here) is held until the writer closes."""
        p = Path(path)
        lock = lock if lock is not None and lock.held else SessionLock.acquire(p)
        try:
            return cls._resume(p, plan, lock)
        except BaseException:
            lock.release()
            raise

    @classmethod
    def _resume(cls, p: Path, plan: Plan, lock: SessionLock) -> SessionWriter:
        s = read_session(p)
        mine = plan.table()
        theirs = s.planned
        same = (
            len(mine) == s.planned_count
            and np.array_equal(mine["index"], theirs["index"])
            and np.allclose(mine["theta_deg"], theirs["theta"])
            and np.allclose(mine["phi_i_deg"], theirs["phi_i"])
            and np.allclose(mine["phi_r_deg"], theirs["phi_r"])
        )
        if not same:
            raise InputError(
                f"{p}: recorded with plan '{s.plan_name}' ({s.planned_count} points), which "
                f"differs from plan '{plan.name}' ({len(mine)} points); cannot resume"
            )
        tmp = p.with_name(p.name + ".resume-tmp")
        write_session(s, tmp, exit_status="running", exit_reason="")
        os.replace(tmp, p)
        f = _open_swmr_write(p)  # a kill from here on leaves a file every reader opens
        w = cls(f, p, set(int(i) for i in s.points["plan_index"]), len(s.points), lock)
        w.start_swmr()
        w._resumed_from = s
        return w

    def _rewrite_header(self, config: str | None, metadata: str | None) -> None:
        """New config and metadata datasets (no new objects in SWMR mode: the file is closed
        and reopened for it, SWMR on again at once by the caller). A new session is made with
        both already (app/run/service.py), so this is for other writers' callers."""
        if self.f.swmr_mode:
            self.f.close()
            self.f = h5py.File(self.path, "r+", libver=LIBVER)
        e = self.f["entry"]
        if config is not None:
            inst = e["instrument"]
            del inst["config"]
            inst.create_dataset("config", data=config).attrs["format"] = "toml"
        if metadata is not None:
            del e["metadata"]
            e.create_dataset("metadata", data=metadata)
            e["metadata"].attrs["format"] = "json"
        self._bind()

    # ------------------------------------------------------------ state
    @property
    def completed(self) -> frozenset[int]:
        """Plan indices stored in the file."""
        return frozenset(self._completed)

    @property
    def points_written(self) -> int:
        return self._n

    @property
    def swmr(self) -> bool:
        return bool(self.f.swmr_mode)

    def start_swmr(self) -> None:
        """Enter SWMR mode (no new objects after this); done on the start document."""
        if not self.f.swmr_mode:
            self.f.flush()
            self.f.swmr_mode = True

    # ------------------------------------------------------------ documents
    # a DocumentRouter: calling the writer with a document calls the method of its kind
    def point(self, doc: PointDoc) -> None:
        self.write_point(doc)

    def log(self, doc: LogDoc) -> None:
        self.write_log(doc.time, doc.message, doc.level)

    def estimate(self, doc: EstimateDoc) -> None:
        self.write_estimate(doc)

    def decision(self, doc: DecisionDoc) -> None:
        self.write_decisions(doc)

    def stop(self, doc: StopDoc) -> None:
        self.finish(doc.exit_status, doc.reason, doc.time)

    def start(self, doc: StartDoc) -> None:
        e = self.f["entry"]
        config = metadata = None  # what the start document adds to the header, if anything
        if doc.config_toml and not doc.resumed and not str(e["instrument/config"].asstr()[()]):
            config = doc.config_toml
        if doc.metadata and not doc.resumed:
            old = json.loads(e["metadata"].asstr()[()])
            merged = {**dict(doc.metadata), **old}
            if merged != old:
                metadata = json.dumps(merged, default=str)
        if config is not None or metadata is not None:
            self._rewrite_header(config, metadata)
        self.start_swmr()
        verb = "resumed" if doc.resumed or self._n else "started"
        self.write_log(
            doc.time,
            f"run {doc.uid} {verb}: plan '{doc.plan_name}', "
            f"{doc.planned} planned, {doc.to_do} to do",
            "info",
        )

    def _check(self) -> None:
        if self._closed:
            raise RuntimeError(f"{self.path}: session writer is closed")
        if self.broken is not None:
            raise OSError(
                f"{self.path}: session file unusable after an earlier write error ({self.broken})"
            )

    def _check_space(self) -> None:
        """Refuse to write when the disk is nearly full: a clean stop with the status written
        beats a failed write (after which HDF5 can no longer close the file properly)."""
        if self.min_free_bytes <= 0:
            return
        try:
            free = shutil.disk_usage(self.path.parent).free
        except OSError:
            return
        if free < self.min_free_bytes:
            raise OSError(
                errno.ENOSPC,
                f"disk nearly full: {free / 1e6:.1f} MB left, "
                f"{self.min_free_bytes / 1e6:.0f} MB needed to go on",
            )

    def write_point(self, doc: PointDoc) -> None:
        """Append one point and flush; raises OSError (e.g. disk full) — then stop the run."""
        self._check()
        self._check_space()
        self.start_swmr()
        row = {
            "plan_index": doc.plan_index,
            "theta": doc.theta_deg,
            "phi_i": doc.commanded["light"],
            "phi_r": doc.commanded["detector"],
            "theta_measured": doc.measured.get("tilt", np.nan),
            "phi_i_measured": doc.measured.get("light", np.nan),
            "phi_r_measured": doc.measured.get("detector", np.nan),
            "signal": doc.signal_a,
            "signal_std": doc.std_a,
            "n_average": doc.n,
            "dark": doc.dark_a,
            "lamp_output": doc.lamp_output,
            "time": doc.time,
            "status": doc.status,
            "range": doc.range_a,
            "brdf": doc.brdf,
            "V": doc.visible,
        }
        n = self._n
        cell = None
        if self._grid is not None and self._maps:
            cell = map_cell(
                self._step, self._grid[1], doc.theta_deg,
                doc.commanded["light"], doc.commanded["detector"],
            )  # fmt: skip
        try:
            for k in self._order:
                ds = self._data[k]
                ds.resize((n + 1,))
                ds[n] = row[k]
            if cell is not None and doc.status == 0:
                for k, ds in self._maps.items():
                    ds[cell] = row[k]
            self.f.flush()
        except Exception as exc:
            self.broken = exc
            raise
        self._n = n + 1
        self._completed.add(int(doc.plan_index))

    def write_log(self, t: float, message: str, level: str = "info") -> None:
        """Append a log line (cut to 512 bytes); not flushed on its own (the next point or the
        close flushes it)."""
        self._check()
        self.start_swmr()
        n = self._n_log
        try:
            for k, v in (
                ("level", encode_fixed(level, 8)),
                ("message", encode_fixed(message, LOG_LEN)),
                ("time", t),
            ):
                self._log[k].resize((n + 1,))
                self._log[k][n] = v
        except Exception as exc:
            self.broken = exc
            raise
        self._n_log = n + 1

    def write_estimate(self, doc: EstimateDoc) -> None:
        """Append one live estimate (ragged x/z arrays + its point count) and flush."""
        self._check()
        self.start_swmr()
        x = np.asarray(doc.x, dtype=float)
        z = np.asarray(doc.z, dtype=float)
        if x.shape != z.shape:
            raise ValueError("estimate x and z differ in length")
        m, k = self._n_xz, self._n_est
        try:
            for name, arr in (("x", x), ("z", z)):
                self._est[name].resize((m + len(arr),))
                self._est[name][m : m + len(arr)] = arr
            vals = {
                "point_count": doc.point_count,
                "time": doc.time,
                "theta": doc.theta_deg,
                "offset": m,
                "length": len(x),
                "residual_rms": doc.residual_rms,
            }
            for name, v in vals.items():
                self._est[name].resize((k + 1,))
                self._est[name][k] = v
            self.f.flush()
        except Exception as exc:
            self.broken = exc
            raise
        self._n_xz, self._n_est = m + len(x), k + 1

    def write_decisions(self, doc: DecisionDoc) -> None:
        """Append an adaptive batch's decision rows and flush (before its points are measured:
        a resume continues the recorded decisions)."""
        self._check()
        if self._dec is None:
            raise RuntimeError(f"{self.path}: the session's plan is not adaptive")
        self.start_swmr()
        n, k = self._n_dec, len(doc.rows)
        cols = {
            "batch": [r.batch for r in doc.rows],
            "index": [r.index for r in doc.rows],
            "theta": [r.theta for r in doc.rows],
            "phi_i": [r.phi_i for r in doc.rows],
            "phi_r": [r.phi_r for r in doc.rows],
            "uncertainty": [r.uncertainty for r in doc.rows],
            "time": [doc.time] * k,
            "reason": [encode_fixed(r.reason, 160) for r in doc.rows],
        }
        try:
            for name, v in cols.items():
                ds = self._dec[name]
                ds.resize((n + k,))
                ds[n : n + k] = v
            self.f.flush()
        except Exception as exc:
            self.broken = exc
            raise
        self._n_dec = n + k

    def finish(self, exit_status: str, reason: str = "", t: float | None = None) -> None:
        """Record the exit status and reason and close (best effort after a write error)."""
        if self._closed:
            return
        if self.broken is not None:  # writing more after a failed write only makes it worse
            self.close()
            return
        try:
            self._end[()] = np.bytes_(encode_fixed(iso_time(t), 40))
            self._status[()] = np.bytes_(encode_fixed(exit_status, 16))
            self._reason[()] = np.bytes_(encode_fixed(reason, REASON_LEN))
            self.f.flush()
        finally:
            self.close()

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        try:
            self.f.close()
        except Exception:  # a broken file (disk full) still has its last flushed state
            if self.broken is None:
                raise
        finally:
            if self.lock is not None:
                self.lock.release()


def _open_swmr_write(path: Path) -> h5py.File:
    """Open a complete, closed session for appending directly in SWMR-write mode
    (``H5F_ACC_RDWR | H5F_ACC_SWMR_WRITE``): an ``r+`` open followed by ``swmr_mode = True``
    left a moment (longer on a loaded machine: seen at 30 ms) in which a kill left the file
    flagged open without SWMR, which readers refuse. With h5py's own file-access list, so that
    readers in this process (the GUI) open it too; the two-step way if that is unavailable."""
    try:
        from h5py._hl.files import make_fapl

        fapl = make_fapl(None, libver=LIBVER)
        flags = h5py.h5f.ACC_RDWR | h5py.h5f.ACC_SWMR_WRITE
    except (ImportError, AttributeError, TypeError):
        return h5py.File(path, "r+", libver=LIBVER)
    return h5py.File(h5py.h5f.open(os.fsencode(path), flags, fapl))


def _publish(tmp: Path, final: Path, overwrite: bool, exists_message: str) -> None:
    """Give the complete file ``tmp`` its name ``final`` in one step: a hard link (which, unlike
    a rename, never replaces a file another process made meanwhile) or, with ``overwrite``, a
    rename; then the folder is fsynced."""
    try:
        if overwrite:
            os.replace(tmp, final)
        else:
            try:
                os.link(tmp, final)
            except FileExistsError:
                raise InputError(exists_message) from None
            except OSError as exc:
                if exc.errno not in (errno.EPERM, errno.EOPNOTSUPP, errno.EXDEV, errno.EMLINK):
                    raise
                if final.exists():  # a file system without hard links
                    raise InputError(exists_message) from None
                os.replace(tmp, final)
            else:
                tmp.unlink()
    except OSError as exc:
        raise InputError(f"{final}: cannot create session file ({describe(exc)})") from None
    fsync_dir(final.parent)


def write_session(
    s: Session, path: str | Path, *, exit_status: str | None = None, exit_reason: str | None = None
) -> None:
    """Write a whole :class:`Session` into a new, closed file at ``path`` (resume, recovery),
    or into a binary file object (``io.BytesIO``: the file's image in memory, for a caller that
    writes it out atomically)."""
    p = path if hasattr(path, "write") else Path(path)
    sample, profile = dict(s.sample), s.sample_profile
    if profile is None and isinstance(sample.get("profile"), str) and sample["profile"]:
        # a format-1 session named its profile's path: a path in a file is data, never opened
        # (issue 27 §6); its name is kept (/entry/sample/profile_file_name)
        sample["profile"] = Path(sample["profile"]).name
    with h5py.File(p, "w", libver=LIBVER) as f:
        planned = s.planned or {k: np.empty(0) for k in ("index", "theta", "phi_i", "phi_r")}
        create_layout(
            f,
            program_version=__version__,
            start_time=s.start_time or iso_time(),
            plan_name=s.plan_name,
            plan_toml=s.plan_toml,
            step_deg=s.step_deg,
            thetas_deg=np.array(s.thetas_deg, dtype=float),
            planned=planned,
            config_toml=s.config_toml,
            instrument_attrs=s.instrument_attrs,
            sample=sample,
            sample_profile=profile,
            calibration=s.calibration,
            calibration_applied=s.calibration_applied,
            metadata=s.metadata,
            adaptive=s.decisions is not None,
        )
        e = f["entry"]
        if s.program_version:
            e["program_name"].attrs["first_version"] = s.program_version
        n = len(s.points)
        for k in POINT_FIELDS:
            ds = e["data"][k]
            ds.resize((n,))
            if n:
                ds[:] = s.points[k]
        grid = map_grid(s.step_deg, s.thetas_deg)
        if grid is not None and n:
            for k in ("V", "brdf"):
                e[f"{k}_map"][k][...] = map_values(s.points, s.step_deg, grid[1], k)
        if s.log:
            t, lv, msg = zip(*s.log, strict=True)
            for k, v in (
                ("time", np.array(t, dtype=float)),
                ("level", [encode_fixed(x, 8) for x in lv]),
                ("message", [encode_fixed(x, LOG_LEN) for x in msg]),
            ):
                e["log"][k].resize((len(t),))
                e["log"][k][:] = v
        if s.estimates:
            xs = np.concatenate([r.x for r in s.estimates])
            zs = np.concatenate([r.z for r in s.estimates])
            lengths = np.array([len(r.x) for r in s.estimates])
            offsets = np.concatenate([[0], np.cumsum(lengths)[:-1]])
            cols = {
                "point_count": [r.point_count for r in s.estimates],
                "time": [r.time for r in s.estimates],
                "theta": [r.theta_deg for r in s.estimates],
                "offset": offsets,
                "length": lengths,
                "residual_rms": [r.residual_rms for r in s.estimates],
                "x": xs,
                "z": zs,
            }
            for k, v in cols.items():
                e["estimates"][k].resize((len(v),))
                e["estimates"][k][:] = v
        if s.decisions is not None and len(s.decisions):
            for k in DECISION_FIELDS:
                e["adaptive"][k].resize((len(s.decisions),))
                e["adaptive"][k][:] = s.decisions[k]
        status = s.exit_status if exit_status is None else exit_status
        reason = s.exit_reason if exit_reason is None else exit_reason
        e["end_time"][()] = np.bytes_(encode_fixed(s.end_time, 40))
        e["exit_status"][()] = np.bytes_(encode_fixed(status or "running", 16))
        e["exit_reason"][()] = np.bytes_(encode_fixed(reason or "", REASON_LEN))
