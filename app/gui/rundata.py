"""The data the views show, without Qt: points on per-plane grids over (phi_i, phi_r).

:class:`RunData` collects points in arrival order (from live :class:`app.documents.PointDoc`
documents or from a session's rows) and keeps, per plane ``theta`` (degrees), the grid
``phi = s, 2s, … < 180`` (CONVENTIONS.md §3) with

- ``V``: the visible measure — the point's ``visible`` when a calibration filled it, else a
  *relative* V from the net current, ``net_a / (lamp_output · cos theta_d)`` (F = 1; the
  responsivity and irradiance are unknown before calibration, and geometric optics is scale-free,
  so the estimator's shape does not depend on that factor);
- ``signal``: the net detector current (A).

``upto(n)`` is the data as it was after the first ``n`` points (the replay timeline).
Estimates (the stream's estimate documents or a session's stored ones) are kept too, with the
point count they were made at.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from app.documents import STATUS_OK, EstimateDoc, PointDoc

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


def relative_visible(net_a: float, lamp_output: float, phi_i_deg: float, phi_r_deg: float) -> float:
    """V up to a constant factor from a net current (A): net / (lamp · cos theta_d), F = 1."""
    cos_d = math.cos(math.radians(0.5 * (phi_i_deg - phi_r_deg)))
    lamp = lamp_output if lamp_output > 0 and math.isfinite(lamp_output) else 1.0
    if cos_d <= 0:
        return math.nan
    return net_a / (lamp * cos_d)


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
    """The grids of one plane: ``V`` and ``signal`` indexed [phi_i, phi_r] (NaN: not measured)."""

    theta_deg: float
    step_deg: float
    phi: np.ndarray
    V: np.ndarray
    signal: np.ndarray
    count: int = 0

    @classmethod
    def empty(cls, theta_deg: float, step_deg: float) -> PlaneGrid:
        n = max(int(math.ceil(180.0 / step_deg - 1e-9)) - 1, 1)
        phi = np.round(np.arange(1, n + 1) * step_deg, 9)
        nan = np.full((n, n), np.nan)
        return cls(float(theta_deg), float(step_deg), phi, nan, nan.copy())

    def cell(self, phi_i_deg: float, phi_r_deg: float) -> tuple[int, int] | None:
        """Grid indices of a point, or None when it is off the grid."""
        i = int(round(phi_i_deg / self.step_deg)) - 1
        j = int(round(phi_r_deg / self.step_deg)) - 1
        n = len(self.phi)
        if not (0 <= i < n and 0 <= j < n):
            return None
        tol = 1e-6 * self.step_deg + 1e-9
        if abs(self.phi[i] - phi_i_deg) > tol or abs(self.phi[j] - phi_r_deg) > tol:
            return None
        return i, j


@dataclass
class RunData:
    """Points in arrival order on per-plane grids of step ``step_deg`` (degrees)."""

    step_deg: float
    thetas_deg: tuple[float, ...] = ()
    planned: int = 0
    calibrated: bool = False
    rows: list[tuple] = field(default_factory=list)
    planes: dict[float, PlaneGrid] = field(default_factory=dict)
    estimates: list[StoredEstimate] = field(default_factory=list)
    off_grid: int = 0

    def __post_init__(self) -> None:
        if not (self.step_deg > 0 and math.isfinite(self.step_deg)):
            self.step_deg = 1.0
        for t in self.thetas_deg:
            self.plane(t)

    def plane(self, theta_deg: float) -> PlaneGrid:
        key = round(float(theta_deg), 6)
        g = self.planes.get(key)
        if g is None:
            g = self.planes[key] = PlaneGrid.empty(key, self.step_deg)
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
        if math.isfinite(visible):
            v = float(visible)
            self.calibrated = True
        elif status != STATUS_OK:
            v = math.nan  # an overflowed reading is never used
        else:
            v = relative_visible(signal_a, lamp_output, phi_i, phi_r)
        self._put((float(theta), float(phi_i), float(phi_r), v, float(signal_a), int(status)))

    def _put(self, row: tuple) -> None:
        theta, phi_i, phi_r, v, signal_a, status = row
        self.rows.append(row)
        g = self.plane(theta)
        c = g.cell(phi_i, phi_r)
        if c is None:
            self.off_grid += 1
            return
        g.V[c] = v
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
        out = RunData(self.step_deg, self.thetas_deg, self.planned)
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
    data = RunData(step, tuple(session.thetas_deg), session.planned_count)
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
