"""The data the views show, without Qt: points on per-plane grids over (phi_i, phi_r).

:class:`RunData` collects points in arrival order (from live :class:`app.documents.PointDoc`
documents or from a session's rows) and keeps, per plane ``theta`` (degrees), the grid
``phi = s, 2s, … < 180`` (docs/conventions.md) with

- ``V``: the visible measure on the one V grid (:class:`app.run.vgrid.VGrid`: status ok, V
  finite, repeated points averaged) — the grid the live estimator, ``estimate SESSION.h5`` and
  replay see; NaN before a calibration gave V (the heat map then shows the signal);
- ``signal``: the net detector current (A), the newest reading of a cell.

``upto(n)`` is the data as it was after the first ``n`` points (the replay timeline).
Estimates (the stream's estimate documents or a session's stored ones) are kept too, with the
point count they were made at.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from app.documents import STATUS_OK, EstimateDoc, PointDoc
from app.run.vgrid import PlaneV, VGrid, plane_key
from estimation.errors import InputError
from estimation.grid import check_step

#: One arrived point: plane, angles (deg), V (relative or calibrated), net current (A), status.
ROW_DTYPE = np.dtype(
    [
        ("theta", "<f8"),
        ("phi_i", "<f8"),
        ("phi_r", "<f8"),
        ("V", "<f8"),
        ("signal", "<f8"),
        ("status", "<i1"),
    ]
)


@dataclass
class StoredEstimate:
    """A cross-section estimate made after ``point_count`` points for plane ``theta_deg``."""

    point_count: int
    theta_deg: float
    x: np.ndarray
    z: np.ndarray
    residual_rms: float = math.nan


@dataclass
class PlaneGrid:
    """The grids of one plane, indexed [phi_i, phi_r] (NaN: not measured): ``V`` (the
    :class:`app.run.vgrid.PlaneV` mean), ``signal``; ``count``: points that arrived."""

    vplane: PlaneV
    signal: np.ndarray
    count: int = 0

    @classmethod
    def empty(cls, theta_deg: float, step_deg: float) -> PlaneGrid:
        vp = PlaneV.empty(theta_deg, step_deg)
        return cls(vp, np.full(vp.V.shape, np.nan))

    @property
    def theta_deg(self) -> float:
        return self.vplane.theta_deg

    @property
    def step_deg(self) -> float:
        return self.vplane.step_deg

    @property
    def phi(self) -> np.ndarray:
        return self.vplane.phi

    @property
    def V(self) -> np.ndarray:  # noqa: N802 - the paper's symbol
        return self.vplane.V

    def cell(self, phi_i_deg: float, phi_r_deg: float) -> tuple[int, int] | None:
        return self.vplane.cell(phi_i_deg, phi_r_deg)


@dataclass
class RunData:
    """Points in arrival order on per-plane grids of step ``step_deg`` (degrees).

    ``reachable``: the points to measure (the start document's ``to_do``: the plan's points
    within the limits), the one total the run bar, the views and a replay show; ``planned``:
    all the plan's points (0: not known)."""

    step_deg: float
    thetas_deg: tuple[float, ...] = ()
    reachable: int = 0
    planned: int = 0
    calibrated: bool = False
    rows: list[tuple] = field(default_factory=list)
    planes: dict[float, PlaneGrid] = field(default_factory=dict)
    estimates: list[StoredEstimate] = field(default_factory=list)
    off_grid: int = 0

    def __post_init__(self) -> None:
        try:
            check_step(self.step_deg)
        except InputError:
            self.step_deg = 1.0
        self.vgrid = VGrid(self.step_deg)
        for t in self.thetas_deg:
            self.plane(t)

    def plane(self, theta_deg: float) -> PlaneGrid:
        key = plane_key(theta_deg)
        g = self.planes.get(key)
        if g is None:
            vp = self.vgrid.plane(key)
            g = self.planes[key] = PlaneGrid(vp, np.full(vp.V.shape, np.nan))
            self.thetas_deg = tuple(sorted(self.planes))
        return g

    def __len__(self) -> int:
        return len(self.rows)

    # ------------------------------------------------------------ adding
    def add(
        self,
        theta: float,
        phi_i: float,
        phi_r: float,
        signal_a: float,
        lamp_output: float,
        visible: float = math.nan,
        status: int = STATUS_OK,
    ) -> None:
        """Add one point: angles (deg), net current (A), lamp output (fraction), V if known."""
        if math.isfinite(visible) and status == STATUS_OK:
            self.calibrated = True
        self._put((float(theta), float(phi_i), float(phi_r), float(visible), float(signal_a),
                   int(status)))  # fmt: skip

    def _put(self, row: tuple) -> None:
        theta, phi_i, phi_r, v, signal_a, status = row
        self.rows.append(row)
        g = self.plane(theta)
        c = g.cell(phi_i, phi_r)
        if c is None:
            self.off_grid += 1
            return
        self.vgrid.add(theta, phi_i, phi_r, v, status)
        g.signal[c] = signal_a if status == STATUS_OK else math.nan
        g.count += 1

    def add_doc(self, doc: PointDoc) -> None:
        self.add(
            doc.theta_deg,
            doc.phi_i_deg,
            doc.phi_r_deg,
            doc.net_a,
            doc.lamp_output,
            doc.visible,
            doc.status,
        )

    def add_estimate_doc(self, doc: EstimateDoc) -> None:
        self.estimates.append(
            StoredEstimate(
                doc.point_count,
                doc.theta_deg,
                np.asarray(doc.x),
                np.asarray(doc.z),
                doc.residual_rms,
            )
        )

    def add_session_points(self, points: np.ndarray) -> None:
        """Add rows of a session's point table (:data:`app.session.layout.POINT_DTYPE`)."""
        for r in points:
            self.add(
                float(r["theta"]),
                float(r["phi_i"]),
                float(r["phi_r"]),
                float(r["signal"] - r["dark"]) if np.isfinite(r["dark"]) else float(r["signal"]),
                float(r["lamp_output"]),
                float(r["V"]),
                int(r["status"]),
            )

    # ------------------------------------------------------------ views
    def upto(self, n: int) -> RunData:
        """The data as it was after the first ``n`` points (estimates made by then included)."""
        out = RunData(self.step_deg, self.thetas_deg, self.reachable, self.planned)
        for r in self.rows[: max(0, int(n))]:
            out._put(r)
        out.calibrated = self.calibrated
        out.estimates = [e for e in self.estimates if e.point_count <= n]
        return out

    def latest_estimate(self, theta_deg: float) -> StoredEstimate | None:
        key = round(float(theta_deg), 6)
        for e in reversed(self.estimates):
            if round(e.theta_deg, 6) == key:
                return e
        return None

    def table(self) -> np.ndarray:
        """The points in arrival order as a structured array of :data:`ROW_DTYPE`."""
        return np.array(self.rows, dtype=ROW_DTYPE)


def from_session(session) -> RunData:
    """The points and stored estimates of a :class:`app.session.Session`."""
    step = session.step_deg
    if not (step > 0 and math.isfinite(step)):
        step = _guess_step(session.points)
    # the total a live run shows: the plan's reachable points (its start document's "to do"),
    # not every planned one
    reach = (getattr(session, "planned", None) or {}).get("reachable")
    total = int(np.asarray(reach).sum()) if reach is not None else session.planned_count
    data = RunData(step, tuple(session.thetas_deg), total, int(session.planned_count or 0))
    data.add_session_points(session.points)
    for e in session.estimates:
        data.estimates.append(StoredEstimate(e.point_count, e.theta_deg, e.x, e.z, e.residual_rms))
    return data


def _guess_step(points: np.ndarray) -> float:
    """The grid step of an explicit-points session: the largest s that puts every angle on
    the grid s, 2s, … (tried among common steps), else 1 degree."""
    if len(points) == 0:
        return 1.0
    phis = np.concatenate([points["phi_i"], points["phi_r"]])
    for s in (10.0, 5.0, 2.0, 1.0, 0.5, 0.25):
        if np.allclose(phis / s, np.round(phis / s), atol=1e-6):
            return s
    return 1.0
