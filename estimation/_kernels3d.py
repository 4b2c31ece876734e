"""Compiled inner loops (numba) of the 3-D forward model; see estimation/forward3d.py.

Height field ``Z[j, i]`` (row j along y, column i along x) on a regular grid, cell (i, j) split by
its diagonal from node (i, j) to node (i+1, j+1) into the lower triangle (type 0, local u ≥ v) and
the upper triangle (type 1, u < v), u = (x − x_i)/dx, v = (y − y_j)/dy. Rays are marched in index
coordinates (X = x/dx, Y = y/dy, z in length units) cell by cell (DDA); inside one cell piece the
ray height and the surface height are both linear in the ray parameter, so the ray passes below
the surface exactly when it does so at a breakpoint (a cell-edge or a diagonal crossing): the test
at the breakpoints is exact for the triangulated surface. Derivation: docs/forward3d.md.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange


@njit(cache=True, nogil=True)
def surface_z(Z, ci, cj, u, v):
    """Height of the triangulated surface in cell (ci, cj) at local (u, v) in [0, 1]²."""
    z00 = Z[cj, ci]
    if u >= v:
        z10 = Z[cj, ci + 1]
        return z00 + u * (z10 - z00) + v * (Z[cj + 1, ci + 1] - z10)
    z01 = Z[cj + 1, ci]
    return z00 + v * (z01 - z00) + u * (Z[cj + 1, ci + 1] - z01)


@njit(cache=True, nogil=True)
def _clip01(a):
    if a < 0.0:
        return 0.0
    if a > 1.0:
        return 1.0
    return a


@njit(cache=True, nogil=True)
def ray_blocked(Z, zmax, eps, ci, cj, u, v, z, ax, ay, az):
    """Is the ray from the surface point (cell ci, cj; local u, v; height z) toward the direction
    (ax, ay, az) — per unit ray length: ax, ay in cells, az in length units, az > 0 — blocked by
    the surface? Grazing (down to ``eps`` below the surface) counts as unblocked; rays that leave
    the grid's footprint or rise above ``zmax`` escape."""
    if ax == 0.0 and ay == 0.0:
        return False  # straight up: a height field cannot cover it
    nxc = Z.shape[1] - 1
    nyc = Z.shape[0] - 1
    X0 = ci + u
    Y0 = cj + v
    if ax > 0.0:
        tx, dtx, sx = (1.0 - u) / ax, 1.0 / ax, 1
    elif ax < 0.0:
        tx, dtx, sx = u / -ax, -1.0 / ax, -1
    else:
        tx, dtx, sx = np.inf, np.inf, 0
    if ay > 0.0:
        ty, dty, sy = (1.0 - v) / ay, 1.0 / ay, 1
    elif ay < 0.0:
        ty, dty, sy = v / -ay, -1.0 / ay, -1
    else:
        ty, dty, sy = np.inf, np.inf, 0
    t = 0.0
    for _ in range(nxc + nyc + 4):
        te = tx if tx < ty else ty
        if ax != ay:
            td = -((X0 - ci) - (Y0 - cj)) / (ax - ay)  # diagonal u = v of this cell
            if td > t and td < te:
                uu = _clip01(X0 + ax * td - ci)
                vv = _clip01(Y0 + ay * td - cj)
                if z + az * td - surface_z(Z, ci, cj, uu, vv) < -eps:
                    return True
        zr = z + az * te
        uu = _clip01(X0 + ax * te - ci)
        vv = _clip01(Y0 + ay * te - cj)
        if zr - surface_z(Z, ci, cj, uu, vv) < -eps:
            return True
        if zr > zmax:
            return False
        if tx <= ty:
            ci += sx
            tx += dtx
        else:
            cj += sy
            ty += dty
        if ci < 0 or ci >= nxc or cj < 0 or cj >= nyc:
            return False
        t = te
    return False


@njit(cache=True, nogil=True)
def _line_point(kind, l, n_lines, t):
    """Local (u, v) of the point at parameter t in [0, 1] on sample line l of a triangle."""
    w = (l + 0.5) / n_lines
    if kind == 0:  # lower triangle u >= v: line v = w, u from w to 1
        return w + t * (1.0 - w), w
    v = 1.0 - w  # upper triangle u < v: line v = 1 - w, u from 0 to v
    return t * v, v


@njit(cache=True, nogil=True)
def _lit(Z, zmax, eps, ci, cj, kind, l, n_lines, t, d):
    u, v = _line_point(kind, l, n_lines, t)
    z = surface_z(Z, ci, cj, u, v)
    return not ray_blocked(Z, zmax, eps, ci, cj, u, v, z, d[0], d[1], d[2])


@njit(parallel=True, cache=True)
def visible3d(
    Z,
    zmax,
    eps,
    tri_ci,
    tri_cj,
    tri_kind,
    tri_area,
    tri_n,
    pair_ptr,
    pair_i,
    pair_j,
    dirs_world,
    dirs_index,
    n_lines,
    n_pts,
    n_bisect,
    n_chunks,
):
    """Sum lit-and-seen triangle area into the (phi_i, phi_r) grid.

    Triangle k (cell tri_ci, tri_cj; kind 0/1; true area; unit normal tri_n[k]) contributes to
    the pairs pair_i/pair_j[pair_ptr[k]:pair_ptr[k+1]] (i <= j; mirrored into [j, i]).
    dirs_world (G, 3): unit directions; dirs_index (G, 3): the same per unit length in index
    coordinates. Each triangle is sampled on ``n_lines`` lines parallel to x (midpoint rule across
    the lines) with ``n_pts`` points per line (ends included); where the lit status changes
    between neighbouring points, the boundary is found by ``n_bisect`` bisection steps.
    Returns V (G, G) in the height field's area unit.
    """
    g = dirs_world.shape[0]
    k_total = tri_ci.size
    out = np.zeros((n_chunks, g, g))
    for c in prange(n_chunks):
        lit = np.zeros((n_lines, n_pts, g), np.bool_)
        done = np.full(g, -1, np.int64)
        facing = np.zeros(g, np.bool_)
        for k in range(c, k_total, n_chunks):
            ci = tri_ci[k]
            cj = tri_cj[k]
            kind = tri_kind[k]
            for q in range(pair_ptr[k], pair_ptr[k + 1]):
                i = pair_i[q]
                j = pair_j[q]
                for a in (i, j):
                    if done[a] == k:
                        continue
                    done[a] = k
                    nd = (
                        tri_n[k, 0] * dirs_world[a, 0]
                        + tri_n[k, 1] * dirs_world[a, 1]
                        + tri_n[k, 2] * dirs_world[a, 2]
                    )
                    facing[a] = nd > 0.0
                    if facing[a]:
                        for l in range(n_lines):
                            for p in range(n_pts):
                                lit[l, p, a] = _lit(
                                    Z, zmax, eps, ci, cj, kind, l, n_lines,
                                    p / (n_pts - 1), dirs_index[a],
                                )  # fmt: skip
                if not (facing[i] and facing[j]):
                    continue
                acc = 0.0
                for l in range(n_lines):
                    weight = 2.0 * (1.0 - (l + 0.5) / n_lines) / n_lines
                    prev = lit[l, 0, i] and lit[l, 0, j]
                    frac = 0.0
                    for p in range(1, n_pts):
                        cur = lit[l, p, i] and lit[l, p, j]
                        t0 = (p - 1) / (n_pts - 1)
                        t1 = p / (n_pts - 1)
                        if cur == prev:
                            if cur:
                                frac += t1 - t0
                        else:
                            lo = t0
                            hi = t1
                            for _ in range(n_bisect):
                                mid = 0.5 * (lo + hi)
                                s = _lit(Z, zmax, eps, ci, cj, kind, l, n_lines, mid, dirs_index[i])
                                if s:
                                    s = _lit(
                                        Z, zmax, eps, ci, cj, kind, l, n_lines, mid, dirs_index[j]
                                    )
                                if s == prev:
                                    lo = mid
                                else:
                                    hi = mid
                            tb = 0.5 * (lo + hi)
                            frac += (tb - t0) if prev else (t1 - tb)
                        prev = cur
                    acc += weight * frac
                val = tri_area[k] * acc
                out[c, i, j] += val
                if i != j:
                    out[c, j, i] += val
    return out.sum(axis=0)
