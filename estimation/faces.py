"""Step 1 of the estimator (paper §3.3): main faces from the maxima of V along half vectors.

A sample (phi_i, phi_r) of the grid of step s belongs to half-vector bin m with
phi_i + phi_r = m·s (h = m·s/2). By eq. 10 occlusion only removes length, so the length of
facets with normal h is d(h) = max V over the bin's samples (eq. 11). Each bin with d(h) above
the noise gives one main face of normal h and length d(h) (the paper's assumption: one facet per
normal).

Reciprocity V(i, r) = V(r, i) lets the two measurements of an unordered pair be averaged, which
halves the noise variance where both exist.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np


@dataclass(slots=True)
class HalfVectorLine:
    """The samples of one half-vector bin, as unordered pairs phi_a < phi_b (degrees).

    ``value`` is the (reciprocity-averaged) V of each pair; NaN pairs are left out. The pair
    phi_a = phi_b (retro-reflection) is kept with phi_a == phi_b.
    """

    m: int
    h_deg: float
    phi_a: np.ndarray
    phi_b: np.ndarray
    value: np.ndarray
    n_measurements: np.ndarray  # 1 or 2 (both orders measured)
    #: max of ``value``: d(h) of eq. 11 before the noise is taken into account
    vmax: float = np.nan


@lru_cache(maxsize=8)
def _pairs_by_half_vector(g: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The grid's unordered pairs i <= j (phi_a <= phi_b), sorted by half-vector bin m = i + j + 2
    and then by i: the same for every V of this size, so computed once."""
    ii, jj = np.triu_indices(g)
    m = ii + jj + 2
    order = np.lexsort((ii, m))
    return ii[order], jj[order], m[order]


def half_vector_lines(V: np.ndarray, step_deg: float) -> list[HalfVectorLine]:
    """Split a (G, G) grid [phi_i, phi_r] (NaN = missing) into its half-vector lines."""
    g = V.shape[0]
    # V(i, r) and V(r, i), the missing ones as 0 (what np.nansum of the two does, 5x faster)
    finite = np.isfinite(V)
    Vz = np.where(finite, V, 0.0)
    n_meas = finite.astype(np.int64)
    n_meas = n_meas + n_meas.T
    total = Vz + Vz.T
    with np.errstate(invalid="ignore", divide="ignore"):
        sym = np.where(n_meas > 0, total / np.maximum(n_meas, 1), np.nan)
    ii, jj, m = _pairs_by_half_vector(g)
    value = sym[ii, jj]
    keep = np.isfinite(value)
    if not keep.all():
        ii, jj, m, value = ii[keep], jj[keep], m[keep], value[keep]
    lines = []
    if m.size == 0:
        return lines
    # gather once, then hand out contiguous slices (the pairs are sorted by bin)
    phi_a, phi_b = (ii + 1) * step_deg, (jj + 1) * step_deg
    count = n_meas[ii, jj]
    starts = np.concatenate(([0], np.flatnonzero(np.diff(m)) + 1))
    maxima = np.maximum.reduceat(value, starts).tolist()
    bounds = [*starts.tolist(), m.size]
    for mm, lo, hi, top in zip(m[starts].tolist(), bounds[:-1], bounds[1:], maxima, strict=True):
        lines.append(
            HalfVectorLine(
                m=mm,
                h_deg=mm * step_deg / 2.0,
                phi_a=phi_a[lo:hi],
                phi_b=phi_b[lo:hi],
                value=value[lo:hi],
                n_measurements=count[lo:hi],
                vmax=top,
            )
        )
    return lines


def estimate_noise(V: np.ndarray, lines: list[HalfVectorLine]) -> tuple[float, float]:
    """Estimate the (absolute floor, relative) noise σ of **one measured sample** of V from the
    data itself; both are 0 for exact data.

    From reciprocity when at least 20 pairs were measured in both orders: V(i, r) = V(r, i)
    exactly (Helmholtz; docs/forward-model.md), so d = (V(i,r) − V(r,i))/√2 has the noise of one
    sample whatever the surface. floor = 1.4826·median|d| where V is below 2 % of its maximum;
    rel from 1.4826·median(|d|/V) where V is above 20 % of it, less the floor's share.

    Otherwise (a one-sided plan, one sample a pair): the floor from the bins that hold no face
    (robust σ about zero), the relative part from the scatter of the top of each main face's
    plateau around its median — except that ties at the top (a fully lit facet gives a run of
    exactly equal values, which noisy data never show) mean exact data.
    """
    rec = _reciprocity_noise(V)
    if rec is not None:
        return rec
    finite = V[np.isfinite(V)]
    if finite.size == 0:
        return 0.0, 0.0
    top = float(np.max(np.abs(finite)))
    maxima = np.array([line.vmax for line in lines]) if lines else np.zeros(1)
    empty = [line.value for line in lines if line.vmax < 0.02 * top]
    floor = 0.0
    if empty:
        vals = np.concatenate(empty)
        floor = 1.4826 * float(np.median(np.abs(vals)))
    return floor, _relative_noise_plateau(lines, maxima, top)


@lru_cache(maxsize=8)
def _upper_pairs(g: int) -> tuple[np.ndarray, np.ndarray]:
    """np.triu_indices(g, k=1): the pairs i < r of a (G, G) grid, computed once per size."""
    return np.triu_indices(g, k=1)


def _reciprocity_noise(V: np.ndarray, min_pairs: int = 20) -> tuple[float, float] | None:
    """Per-sample (floor, rel) from the pairs measured in both orders; None if too few."""
    ii, jj = _upper_pairs(V.shape[0])
    a, b = V[ii, jj], V[jj, ii]
    ok = np.isfinite(a) & np.isfinite(b)
    if ok.sum() < min_pairs:
        return None
    a, b = a[ok], b[ok]
    d = np.abs(a - b) / np.sqrt(2.0)
    m = 0.5 * (a + b)
    top = float(np.max(np.abs(m)))
    if top <= 0 or float(np.max(d)) <= 1e-12 * top:
        return 0.0, 0.0
    low = np.abs(m) < 0.02 * top
    floor = 1.4826 * float(np.median(d[low])) if low.sum() >= min_pairs else 0.0
    high = m > 0.2 * top
    rel = 0.0
    if high.sum() >= min_pairs:
        q = 1.4826 * float(np.median(d[high] / m[high]))
        rel = float(np.sqrt(max(q**2 - (floor / float(np.median(m[high]))) ** 2, 0.0)))
    return floor, rel


def _relative_noise_plateau(lines: list[HalfVectorLine], maxima: np.ndarray, top: float) -> float:
    rel, ties = [], 0
    for line, mx in zip(lines, maxima, strict=True):
        if mx < 0.2 * top or line.value.size < 6:
            continue
        top_two = np.sort(line.value)[-2:]
        ties += bool(top_two[1] - top_two[0] <= 1e-12 * mx)
        plateau = line.value[line.value > mx - 0.05 * mx]
        if plateau.size >= 4:
            med = np.median(plateau)
            rel.append(1.4826 * np.median(np.abs(plateau - med)) / med)
    if ties >= 2:
        return 0.0
    return float(np.median(rel)) if rel else 0.0
