"""Compiled inner loops (numba) for the grid forward model; see estimation/forward.py.

The scatter of per-facet visibility into the (phi_i, phi_r) grid: in numpy it needs several
(G × N) gathers and temporaries and dominated the run time (docs/benchmarks.md). And the lit
boundaries of the grid's directions, for the grid forward model: the numpy version
(estimation.visibility) costs ~20 array operations a call, which for the estimator's profiles
(10–300 facets, thousands of calls) was most of the forward model's time.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, nogil=True)
def _both_lit(c1, r1, c2, r2):
    lo1 = c1 if r1 else 0.0
    hi1 = 1.0 if r1 else c1
    lo2 = c2 if r2 else 0.0
    hi2 = 1.0 if r2 else c2
    v = min(hi1, hi2) - max(lo1, lo2)
    return v if v > 0.0 else 0.0


@njit(cache=True, nogil=True)
def _both_unlit(c1, r1, c2, r2):
    # complement of [0, c] is (c, 1]; complement of [c, 1] is [0, c)
    lo1 = 0.0 if r1 else c1
    hi1 = c1 if r1 else 1.0
    lo2 = 0.0 if r2 else c2
    hi2 = c2 if r2 else 1.0
    v = min(hi1, hi2) - max(lo1, lo2)
    return v if v > 0.0 else 0.0


@njit(cache=True, nogil=True)
def grid_scatter(cT, right, lengths, hbin, parts):
    """Sum facet lengths into the grid.

    cT : (N, G) lit boundaries (transposed), right : (G,) bool, lengths : (N,),
    hbin : (N,) half-vector bin m of each facet (h = m·s/2), so that with light from grid index i
    (phi_i = (i+1)·s) facet k lands at phi_r index m_k − i − 2.
    Returns (5, G, G): V, d, d_m(i,r), d_m(r,i), d_c (only V unless ``parts``).
    """
    n, g = cT.shape
    out = np.zeros((5 if parts else 1, g, g))
    for k in range(n):
        L = lengths[k]
        m = hbin[k]
        for i in range(g):
            j = m - i - 2
            if j < 0 or j >= g:
                continue
            ci = cT[k, i]
            cr = cT[k, j]
            ri = right[i]
            rr = right[j]
            out[0, i, j] += L * _both_lit(ci, ri, cr, rr)
            if parts:
                fi = 1.0 - ci if ri else ci
                fr = 1.0 - cr if rr else cr
                out[1, i, j] += L
                out[2, i, j] += L * (1.0 - fi)
                out[3, i, j] += L * (1.0 - fr)
                out[4, i, j] += L * _both_unlit(ci, ri, cr, rr)
    return out


@njit(cache=True, nogil=True)
def _boundary(horizon, uk, du, back):
    """c = clip((horizon − u_k)/du, 0, 1) on a front-facing facet (du > 0), else ``back``."""
    if du > 0:
        f = (horizon - uk) / du
        return 0.0 if f < 0.0 else (1.0 if f > 1.0 else f)
    return back


@njit(cache=True, nogil=True)
def lit_boundaries(x, z, s, co, right, periodic, width):
    """The lit interval's boundary c of every facet from every direction, as an (N, G) array
    (facet-major, what :func:`grid_scatter` reads), with the same arithmetic as
    estimation.visibility._boundary_block: u = x sin φ − z cos φ, the suffix minimum (φ ≤ 90°)
    or prefix maximum (φ > 90°) of u as the horizon, c = clip((horizon − u_k)/du_k, 0, 1) on
    front-facing facets (du_k > 0), else 0 (left-anchored) or 1 (right-anchored). One sweep
    over the facets per side, all directions of that side at once (contiguous writes).

    x, z : (N+1,) vertices relative to the first; s, co : (G,) sin φ, cos φ; right : (G,) φ > 90°.
    """
    n = x.size - 1
    g = s.size
    cT = np.empty((n, g))
    h = np.empty(g)
    wrap = np.zeros(g)
    for i in range(g):
        h[i] = x[n] * s[i] - z[n] * co[i] if not right[i] else x[0] * s[i] - z[0] * co[i]
    if periodic:
        for i in range(g):
            wrap[i] = h[i]
        for j in range(n + 1):
            for i in range(g):
                u = x[j] * s[i] - z[j] * co[i]
                if right[i]:
                    if u > wrap[i]:
                        wrap[i] = u
                elif u < wrap[i]:
                    wrap[i] = u
        for i in range(g):
            wrap[i] = wrap[i] - width * s[i] if right[i] else wrap[i] + width * s[i]
    # φ ≤ 90°: k from the right end, h = min_{j > k} u_j
    for k in range(n - 1, -1, -1):
        for i in range(g):
            if right[i]:
                continue
            uk = x[k] * s[i] - z[k] * co[i]
            du = (x[k + 1] * s[i] - z[k + 1] * co[i]) - uk
            hk = min(h[i], wrap[i]) if periodic else h[i]
            cT[k, i] = _boundary(hk, uk, du, 0.0)
            if uk < h[i]:
                h[i] = uk
    # φ > 90°: k from the left end, h = max_{j <= k} u_j
    for k in range(n):
        for i in range(g):
            if not right[i]:
                continue
            uk = x[k] * s[i] - z[k] * co[i]
            if uk > h[i]:
                h[i] = uk
            du = (x[k + 1] * s[i] - z[k + 1] * co[i]) - uk
            hk = max(h[i], wrap[i]) if periodic else h[i]
            cT[k, i] = _boundary(hk, uk, du, 1.0)
    return cT


@njit(cache=True, nogil=True)
def max_abs_diff(a, b, mask):
    """max |a − b| over the entries where ``mask`` is True (0 if none): the estimator's residual
    against V in its inner loops, where numpy's masked gather cost 6× the forward model."""
    r = 0.0
    for i in range(a.shape[0]):
        for j in range(a.shape[1]):
            if mask[i, j]:
                d = abs(a[i, j] - b[i, j])
                if d > r:
                    r = d
    return r


@njit(cache=True, nogil=True)
def masked_rss(a, b, mask):
    """sqrt(Σ (a − b)²) over the entries where ``mask`` is True: the refinement's one residual
    for everything outside the faces' bins (a filler must stay unseen), without the two
    gathers of ~30k values a call that numpy needs."""
    s = 0.0
    for i in range(a.shape[0]):
        for j in range(a.shape[1]):
            if mask[i, j]:
                d = a[i, j] - b[i, j]
                s += d * d
    return np.sqrt(s)


@njit(cache=True, nogil=True)
def grid_visible(x, z, s, co, right, step_deg):
    """V of the finite profile (x, z) on the grid (sines, cosines and which directions lie past
    90°: forward.grid_directions): visible_measure's arithmetic, for the estimator's inner loops
    (no Profile, no numpy calls between the kernels). x must increase strictly."""
    n = x.size
    cT = lit_boundaries(x - x[0], z - z[0], s, co, right, False, x[n - 1] - x[0])
    dx = x[1:] - x[:-1]
    dz = z[1:] - z[:-1]
    hbin = np.floor(2.0 * np.degrees(np.arctan2(dx, -dz)) / step_deg + 0.5 + 1e-9).astype(np.int64)
    return grid_scatter(cT, right, np.hypot(dx, dz), hbin, False)[0]


@njit(cache=True, nogil=True)
def _residual_of(x, z, V, mask, s, co, right, step_deg):
    """max |V(x, z) − V| over ``mask``, V(x, z) from grid_visible."""
    return max_abs_diff(grid_visible(x, z, s, co, right, step_deg), V, mask)


@njit(cache=True, nogil=True)
def slide_scan(x, z, j, e0, e1, ts, lo, hi, V, mask, s, co, right, step_deg):
    """stages.fillers._slide_fillers's scan, compiled: for each shift t of ``ts`` (length units),
    vertex j of the finite profile (x, z) moved by t·(e0, e1) — skipped unless its x stays
    strictly between ``lo`` and ``hi`` — and the residual of _residual_of. Returns (best
    residual, its t), the first of equal ones; (inf, 0) if no t is admissible. In Python each
    trial cost ~3× the model itself (a Profile, the masked residual)."""
    best_r = np.inf
    best_t = 0.0
    xt = x.copy()
    zt = z.copy()
    for t in ts:
        xj = x[j] + t * e0
        if not (lo < xj < hi):
            continue
        xt[j] = xj
        zt[j] = z[j] + t * e1
        r = _residual_of(xt, zt, V, mask, s, co, right, step_deg)
        if r < best_r:
            best_r = r
            best_t = t
    return best_r, best_t


@njit(cache=True, nogil=True)
def residuals_of(X, Z, V, mask, s, co, right, step_deg):
    """_residual_of for each row of X, Z (k profiles of the same vertex count), shape (k,)."""
    out = np.empty(X.shape[0])
    for q in range(X.shape[0]):
        out[q] = _residual_of(X[q].copy(), Z[q].copy(), V, mask, s, co, right, step_deg)
    return out
