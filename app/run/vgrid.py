"""The one V grid: per plane theta, V on the grid phi = s, 2s, … < 180 (docs/conventions.md).

Live (:mod:`app.run.live_estimate`), offline (``estimate SESSION.h5``), replay and the GUI's views
all put points on a :class:`VGrid`, so they see the same grid for the same points:

- a point counts when its status is ok and its V is finite (an overflowed or uncalibrated
  reading never enters the grid);
- a point off the grid (an angle not a multiple of the step within 1e-6 of a step) is counted in
  :attr:`VGrid.off_grid` and left out;
- **repeated points are averaged** (the mean of every V measured at that cell), whatever order
  they came in — a resumed session, a replay and a live run give the same grid.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from estimation.grid import check_step

STATUS_OK = 0


def plane_key(theta_deg: float) -> float:
    """The dictionary key of a plane theta (degrees, rounded to 1e-6)."""
    return round(float(theta_deg), 6)


@dataclass
class PlaneV:
    """One plane: ``V`` (the mean per cell, NaN where nothing was measured), ``sums`` and
    ``counts`` (how many values were averaged), indexed [phi_i, phi_r]."""

    theta_deg: float
    step_deg: float
    phi: np.ndarray
    V: np.ndarray
    sums: np.ndarray
    counts: np.ndarray

    @classmethod
    def empty(cls, theta_deg: float, step_deg: float) -> PlaneV:
        n = check_step(step_deg)
        phi = np.round(np.arange(1, n + 1) * float(step_deg), 9)
        return cls(
            plane_key(theta_deg),
            float(step_deg),
            phi,
            np.full((n, n), np.nan),
            np.zeros((n, n)),
            np.zeros((n, n), dtype=np.int64),
        )

    @property
    def measured(self) -> int:
        """Cells holding a V."""
        return int((self.counts > 0).sum())

    def cell(self, phi_i_deg: float, phi_r_deg: float) -> tuple[int, int] | None:
        """Grid indices of a point, or None when it is off the grid."""
        s = self.step_deg
        i = int(round(phi_i_deg / s)) - 1
        j = int(round(phi_r_deg / s)) - 1
        n = len(self.phi)
        if not (0 <= i < n and 0 <= j < n):
            return None
        tol = 1e-6 * s + 1e-9
        if abs(self.phi[i] - phi_i_deg) > tol or abs(self.phi[j] - phi_r_deg) > tol:
            return None
        return i, j

    def put(self, i: int, j: int, v: float) -> None:
        self.sums[i, j] += v
        self.counts[i, j] += 1
        self.V[i, j] = self.sums[i, j] / self.counts[i, j]

    def copy(self) -> PlaneV:
        return PlaneV(
            self.theta_deg, self.step_deg, self.phi, self.V.copy(), self.sums.copy(),
            self.counts.copy(),
        )  # fmt: skip


class VGrid:
    """V of every plane seen, on the grid of step ``step_deg`` (see the module docstring)."""

    def __init__(self, step_deg: float) -> None:
        check_step(step_deg)
        self.step_deg = float(step_deg)
        self.planes: dict[float, PlaneV] = {}
        self.off_grid = 0
        self.points = 0  # values put on the grid

    def plane(self, theta_deg: float) -> PlaneV:
        key = plane_key(theta_deg)
        p = self.planes.get(key)
        if p is None:
            p = self.planes[key] = PlaneV.empty(key, self.step_deg)
        return p

    def add(
        self, theta_deg: float, phi_i_deg: float, phi_r_deg: float, v: float, status: int = 0
    ) -> bool:
        """Put one point on the grid; False when it does not count (status, V, off grid)."""
        if status != STATUS_OK or not math.isfinite(v):
            return False
        p = self.plane(theta_deg)
        c = p.cell(float(phi_i_deg), float(phi_r_deg))
        if c is None:
            self.off_grid += 1
            return False
        p.put(c[0], c[1], float(v))
        self.points += 1
        return True

    def add_points(self, points: np.ndarray) -> int:
        """Put a session's point rows (``theta``, ``phi_i``, ``phi_r``, ``V``, ``status``) on the
        grid, in order; returns how many counted."""
        n = 0
        for r in points:
            n += self.add(
                float(r["theta"]), float(r["phi_i"]), float(r["phi_r"]), float(r["V"]),
                int(r["status"]),
            )  # fmt: skip
        return n

    def grids(self) -> dict[float, np.ndarray]:
        """``{theta: V}`` copies of the planes that hold at least one value."""
        return {t: p.V.copy() for t, p in self.planes.items() if p.measured}

    def copy(self) -> VGrid:
        out = VGrid(self.step_deg)
        out.planes = {t: p.copy() for t, p in self.planes.items()}
        out.off_grid, out.points = self.off_grid, self.points
        return out

    @classmethod
    def from_points(cls, step_deg: float, points: np.ndarray) -> VGrid:
        g = cls(step_deg)
        g.add_points(points)
        return g
