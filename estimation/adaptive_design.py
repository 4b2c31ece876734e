"""The adaptive plan's numerical design: which measurements shrink the estimate's uncertainty,
tell joins apart and locate shadow edges, as pure functions on profiles and arrays.

:mod:`app.plans.adaptive` (the planner) keeps the bookkeeping — candidates, bins, decisions,
budgets — and calls these for the numbers. Nothing here knows a plan, a device or a document.

- **linearised uncertainty** — :func:`vertex_covariance` (a least-squares covariance of the
  facet lengths and normals from the measured cells of V, the normals also known to their
  half-vector bin) and :func:`vertex_stds` (each vertex's standard uncertainty along its worst
  direction); :func:`greedy_uncertainty_points`, the points that shrink the worst vertex's
  variance most per second of motion, the covariance updated after each pick (rank one);
- **noise** — :func:`survey_noise_floor` (the absolute noise of one V sample from a survey's
  near-zero values) and :func:`edge_differs` (two neighbours of a bin differ beyond the noise);
- **joins** — :func:`join_chi2` (the chi-square of two joins' V difference over a set of cells),
  :func:`model_kinks` (a model V's shadow edges along a bin), :func:`same_profile`,
  :func:`vertex_difference`.

Deterministic: order-fixed products (:mod:`estimation.linalg`), stable sorts. Angles in degrees
(radians inside the covariance); V in the profile's length unit; uncertainties in that unit
unless said otherwise.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from estimation import linalg

#: Relative noise of one V sample assumed before the estimator has measured it (1 %).
REL_GUESS = 0.01
#: Bisect an interval whose two ends differ by more than this many sigma of their noise ...
EDGE_SIGMA = 3.0
#: ... and by more than this fraction of the bin's d(h).
EDGE_FRACTION = 0.01


# ---------------------------------------------------------------------- linearised uncertainty
def same_profile(a, b, tol: float = 1e-9) -> bool:
    """Two profiles with the same vertices (both started at (0, 0)), within ``tol`` of
    ``b``'s width."""
    return a.x.shape == b.x.shape and bool(
        np.allclose(a.x - a.x[0], b.x - b.x[0], atol=tol * b.width)
        and np.allclose(a.z - a.z[0], b.z - b.z[0], atol=tol * b.width)
    )


def vertex_difference(a, b) -> float:
    """The largest distance between corresponding vertices of two profiles, both started at
    (0, 0), as a fraction of ``b``'s width; inf for another vertex count."""
    if a.x.shape != b.x.shape:
        return math.inf
    pa = np.stack([a.x - a.x[0], a.z - a.z[0]], 1)
    pb = np.stack([b.x - b.x[0], b.z - b.z[0]], 1)
    return float(np.abs(pa - pb).max()) / float(b.width)


def facet_params(prof) -> tuple[np.ndarray, np.ndarray]:
    """The facets' lengths (length unit) and normal angles alpha (rad)."""
    dx, dz = np.diff(prof.x), np.diff(prof.z)
    return np.hypot(dx, dz), np.arctan2(dx, -dz)  # lengths, normal angles (rad)


def _fromfacet_params(L: np.ndarray, a: np.ndarray):
    from estimation.profile import Profile

    w = np.stack([L * np.sin(a), -L * np.cos(a)], 1)
    v = np.vstack([[0.0, 0.0], np.cumsum(w, 0)])
    return Profile(v[:, 0], v[:, 1])


def jacobian(prof, step: float) -> np.ndarray:
    """dV/dparam on the whole grid, (P, G, G): the facets' lengths then their normals
    (one-sided differences small enough to keep every normal inside its bin)."""
    from estimation.errors import InputError
    from estimation.forward import visible_measure

    L, a = facet_params(prof)
    base = visible_measure(_fromfacet_params(L, a), step)
    n = L.size
    out = np.empty((2 * n,) + base.shape)
    dl = 1e-4 * float(L.sum())
    da = math.radians(0.01 * step)
    for k in range(n):
        L2 = L.copy()
        L2[k] += dl
        out[k] = (visible_measure(_fromfacet_params(L2, a), step) - base) / dl
        for sign in (1.0, -1.0):  # a normal at the edge of the range: the other side
            a2 = a.copy()
            a2[k] += sign * da
            try:
                out[n + k] = (visible_measure(_fromfacet_params(L, a2), step) - base) / (sign * da)
                break
            except InputError:  # the turned facet no longer goes left to right
                out[n + k] = 0.0
    return out


def vertex_covariance(prof, V: np.ndarray, sigma: np.ndarray, step: float):
    """(covariance of the parameters, per-vertex 2×P Jacobians) from the measured cells of V;
    the normals also known to their half-vector bin (a uniform prior of width s/2)."""
    L, a = facet_params(prof)
    n = L.size
    J = jacobian(prof, step)
    mask = np.isfinite(V)
    Jm = J[:, mask] / sigma[mask]  # (P, m)
    F = linalg.gram(Jm.T)
    prior = math.radians(step / 2.0) / math.sqrt(12.0)
    F[n:, n:] += np.eye(n) / prior**2
    F += np.eye(2 * n) / float(L.sum()) ** 2  # every length known within the width
    C = linalg.inv_spd(F)
    # vertex k = sum_{l<k} L_l e(a_l): d/dL_l = e(a_l), d/da_l = L_l (cos a_l, sin a_l)
    e = np.stack([np.sin(a), -np.cos(a)], 1)
    de = np.stack([L * np.cos(a), L * np.sin(a)], 1)
    A = np.zeros((n + 1, 2, 2 * n))
    for k in range(1, n + 1):
        A[k, :, :k] = e[:k].T
        A[k, :, n : n + k] = de[:k].T
    return C, A


def vertex_stds(C: np.ndarray | None, A: np.ndarray) -> np.ndarray:
    """Per vertex: the standard uncertainty along its worst direction (length unit)."""
    if C is None:
        return np.zeros(0)
    K, _, P = A.shape
    AC = linalg.matmul(A.reshape(-1, P), C).reshape(K, 2, P)
    a = np.sum(AC[:, 0] * A[:, 0], axis=1)
    b = np.sum(AC[:, 0] * A[:, 1], axis=1)
    d = np.sum(AC[:, 1] * A[:, 1], axis=1)
    top = 0.5 * (a + d) + np.hypot(0.5 * (a - d), b)  # the 2 × 2 covariance's larger eigenvalue
    return np.sqrt(np.maximum(top, 0.0))


def greedy_uncertainty_points(
    J: np.ndarray,
    sig2: np.ndarray,
    cov: np.ndarray,
    A: np.ndarray,
    width: float,
    target: float,
    n_max: int,
    seconds_to: Callable[[int | None], np.ndarray],
) -> list[tuple[int, int, float]]:
    """Greedy design: up to ``n_max`` candidates, each the one that shrinks the worst
    vertex's variance most per second of motion, the covariance updated after each pick
    (rank one). ``J``: (n, P) dV/dparam at the candidates; ``sig2``: (n,) their noise
    variance; ``cov``, ``A``: :func:`vertex_covariance`; ``width``: the profile's width;
    ``target``: stop once the worst vertex's uncertainty is below it (fraction of the width);
    ``seconds_to(c)``: the seconds from candidate ``c`` (None: from where the arms are) to every
    candidate. Returns (candidate, worst vertex, its uncertainty in length units) per pick."""
    C = cov.copy()
    taken = np.zeros(J.shape[0], bool)
    picks: list[tuple[int, int, float]] = []
    here: int | None = None
    for _ in range(n_max):
        vs = vertex_stds(C, A)
        k = int(np.argmax(vs))
        if vs[k] / width <= target:
            break
        # order-fixed products (estimation.linalg): the points chosen are the same on every
        # machine
        U = linalg.matmul(A[k], C)  # (2, P)
        num = np.sum(linalg.matmul(J, U.T) ** 2, axis=1)  # ||A_k C J_c||^2
        den = sig2 + np.sum(linalg.matmul(J, C) * J, axis=1)
        gain = num / den
        t = seconds_to(here)
        score = np.where(taken, -1.0, gain / np.maximum(t, 1e-3))
        c = int(np.argmax(score))
        if score[c] <= 1e-12 * vs[k] ** 2 or gain[c] <= 1e-6 * vs[k] ** 2:
            break
        taken[c] = True
        Jc = J[c]
        CJ = linalg.matmul(C, Jc)
        C = C - np.outer(CJ, CJ) / (sig2[c] + linalg.dot(Jc, CJ))
        picks.append((c, k, float(vs[k])))
        here = c
    return picks


# ---------------------------------------------------------------------- noise and edges
def survey_noise_floor(values: np.ndarray, floor: float) -> float:
    """The absolute noise of one V sample: ``floor`` (the calibration's), or, when larger, the
    robust spread (1.4826 × median) of the survey's near-zero values (below 2 % of its largest;
    at least 8 of them). ``values``: the survey's finite values."""
    if values.size == 0:
        return floor
    top = float(np.max(np.abs(values)))
    low = np.abs(values[np.abs(values) < 0.02 * top])
    data = 1.4826 * float(np.median(low)) if low.size >= 8 else 0.0
    return max(floor, data)


def edge_differs(va: float, vb: float, floor: float, d: float) -> bool:
    """Two measured neighbours along a bin differ by more than EDGE_SIGMA of their noise
    (``floor`` + REL_GUESS of the larger) and by more than EDGE_FRACTION of the bin's largest
    V ``d``: a shadow edge lies between them."""
    sig = floor + REL_GUESS * max(abs(va), abs(vb))
    return abs(va - vb) > max(EDGE_SIGMA * sig, EDGE_FRACTION * d)


def model_kinks(mv: np.ndarray, sg: np.ndarray) -> np.ndarray:
    """The positions along a bin where a model V ``mv`` kinks (a second difference above
    EDGE_SIGMA of the noise ``sg`` there): its shadow edges. Indices into ``mv``."""
    d2 = np.abs(mv[:-2] - 2 * mv[1:-1] + mv[2:])
    return np.nonzero(d2 > EDGE_SIGMA * sg[1:-1])[0] + 1


def join_chi2(Va: np.ndarray, Vb: np.ndarray, sigma: np.ndarray) -> np.ndarray:
    """Per cell, the squared difference of two joins' V in units of one sample's noise
    (summed over cells: the chi-square that tells them apart)."""
    return ((Va - Vb) / sigma) ** 2
