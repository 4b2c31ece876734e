"""The in-plane measurement grid of docs/conventions.md §3.

phi = s, 2s, … < 180 (degrees) for a step s that divides 180. A sample (phi_i, phi_r) collects the
facets whose normal angle alpha lies in [h − s/4, h + s/4), h = (phi_i + phi_r)/2: for a given
phi_i, a facet lands in the phi_r bin j·s with j = floor((2·alpha − phi_i)/s + 1/2).
"""

from __future__ import annotations

import numpy as np

from estimation.errors import InputError

#: Tolerance (in units of the step) for deciding that a value lies on the grid.
GRID_TOL = 1e-6
#: Added to bin coordinates so that a normal exactly on a bin's lower edge (in exact arithmetic)
#: is not pushed into the bin below by rounding in atan2.
_BIN_EPS = 1e-9
#: The finest grid supported: G = 180/s − 1 grid angles at most (s = 0.1°). A (G, G) grid of V
#: is then 26 MB, and the estimator holds a few of them.
MAX_GRID = 1799


def check_step(step_deg: float) -> int:
    """Validate a grid step and return the number of grid angles G = 180/s − 1."""
    s = float(step_deg)
    if not np.isfinite(s) or s <= 0:
        raise InputError(f"the step must be a positive number of degrees, got {step_deg!r}")
    n = 180.0 / s
    if abs(n - round(n)) > GRID_TOL * n or round(n) < 2:
        raise InputError(f"the step {step_deg:g}° does not divide 180°")
    if round(n) - 1 > MAX_GRID:
        raise InputError(
            f"the step {step_deg:g}° is finer than the finest supported "
            f"({180.0 / (MAX_GRID + 1):g}°, {MAX_GRID} grid angles)"
        )
    return int(round(n)) - 1


def checked_grid(values, step_deg: float) -> tuple[int, np.ndarray, np.ndarray, float]:
    """(G, the values as floats, the measured mask, the largest value) of a (G, G) grid the
    estimators can use (NaN = not measured), or an InputError naming what is wrong: the shape,
    no measured sample, or nothing positive."""
    g = check_step(step_deg)
    V = np.asarray(values, dtype=float)
    if V.shape != (g, g):
        raise InputError(f"the grid has shape {V.shape}, the {step_deg:g}° grid needs ({g}, {g})")
    mask = np.isfinite(V)
    if not mask.any():
        raise InputError("no measured sample")
    top = float(np.nanmax(V))
    if not top > 0:
        raise InputError("every measured value is zero or negative")
    return g, V, mask, top


def grid_angles(step_deg: float) -> np.ndarray:
    """phi = s, 2s, …, 180 − s (degrees), shape (G,)."""
    g = check_step(step_deg)
    return step_deg * np.arange(1, g + 1)


def half_vector_bin(alpha_deg, step_deg: float) -> np.ndarray:
    """Index m of the half-vector bin h = m·s/2 that contains alpha: alpha in [h − s/4, h + s/4)."""
    return np.floor(2.0 * np.asarray(alpha_deg) / step_deg + 0.5 + _BIN_EPS).astype(np.int64)
