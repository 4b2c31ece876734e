"""Compiled inner loops (numba) for the grid forward model; see estimation/forward.py.

Only the scatter of per-facet visibility into the (phi_i, phi_r) grid is compiled: in numpy it
needs several (G × N) gathers and temporaries and dominated the run time (docs/benchmarks.md).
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
