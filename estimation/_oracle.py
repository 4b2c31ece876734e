"""The experiment's determinedness oracle, compiled: does another order of the true facets give
the same V? (estimation.experiment.other_order_matches; docs/experiments.md, "determined").

A depth-first search over the permutations of the true facet vectors, building the profile
from the left, pruned by what a prefix already fixes. For a direction with phi > 90° (light and
view from the −x side) the lit part of a facet is [c, 1] with c = clip((max_{j≤k} u_j − u_k) /
du_k, 0, 1) (estimation.visibility): it depends only on the vertices up to the facet's start,
i.e. on the facets left of it and on itself. So a sample (phi_i, phi_r) with *both* angles
past 90° takes from facet k the length L_k·(1 − max(c_k(phi_i), c_k(phi_r))) (both intervals
right-anchored), fixed as soon as k is placed. Once every facet of the sample's half-vector
bin is placed, the sample's V is final and must equal the true V within the tolerance; before
that the placed facets' partial sum (each term ≥ 0) must not exceed it by more. A prefix that
breaks either rule has no completion whose V is within the tolerance of the true V at every
sample, so the branch is cut. A complete order is checked on the whole grid with the forward
model (the arithmetic of estimation.forward.visible_measure, on the facets' bins only).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from estimation._kernels import _both_lit, _boundary, lit_boundaries


@njit(cache=True, nogil=True)
def search_other_order(
    w,
    slot,
    slot_total,
    soff,
    si,
    sj,
    st,
    need,
    V,
    tol,
    s,
    co,
    right,
    step_deg,
    r0,
    max_nodes,
    found_order,
):
    """Search the orders of the facet vectors ``w`` (n, 2; the true order) for one that is not
    the true profile and whose V is within ``tol`` of ``V`` at every sample.

    The order is built from both ends, a facet at the left end, then one at the right end, and
    so on: the left block is a prefix of the profile, checked on its samples past 90°; the
    right block is a prefix of the mirror image (x → −x: the facets reversed, each (dx, −dz);
    phi → 180° − phi, grid index i → G − 1 − i), checked the same way on the mirror's samples,
    which are the profile's samples with both angles below 90°.

    slot : (n,) index of each facet's half-vector bin among the bins present (the same in the
    mirror); slot_total : (B,) facets per bin; soff : (2, B+1) offsets into si, sj, st for the
    profile (row 0) and its mirror (row 1): per bin, the samples with both grid indices ≥ r0 and
    their true V (the mirror's from the mirrored V); need : (2, B, G − r0) per side, bin and
    direction past 90° the largest true V of a sample with that direction (the bin's facets'
    length lit from it must reach it: a sample is lit from both of its directions); s, co,
    right : the grid's sines, cosines, phi > 90°; found_order : (n,) int64, filled with the
    order found (indices into ``w``, left to right). Returns (found, nodes, leaves); nodes >
    max_nodes: the search gave up.
    """
    n = w.shape[0]
    g = s.size
    nr = g - r0
    L = np.empty(n)
    wm = np.empty((2, n, 2))  # the facets as the profile (0) and the mirror (1) see them
    for k in range(n):
        L[k] = np.hypot(w[k, 0], w[k, 1])
        wm[0, k, 0] = w[k, 0]
        wm[0, k, 1] = w[k, 1]
        wm[1, k, 0] = w[k, 0]
        wm[1, k, 1] = -w[k, 1]
    nb = slot_total.size
    X = np.zeros((2, n + 1))
    Z = np.zeros((2, n + 1))
    H = np.empty((2, n + 1, nr))  # H[side, t]: max of u over that side's vertices 0..t-1
    C = np.empty((n, nr))  # c of the facet placed at each depth, per direction past 90°
    pick = np.full(n, -1, np.int64)  # the facet placed at each depth
    used = np.zeros(n, np.bool_)
    placed = np.zeros((2, nb), np.int64)
    acc = np.zeros(st.size)
    lit = np.zeros((2, nb, nr))  # per side and bin: the placed facets' length lit, per direction
    nxt = np.zeros(n + 1, np.int64)
    order = np.empty(n, np.int64)
    x = np.empty(n + 1)
    z = np.empty(n + 1)
    line = np.empty((nb, g))
    nodes = 0
    leaves = 0
    depth = 0
    for r in range(nr):
        H[0, 0, r] = -np.inf
        H[1, 0, r] = -np.inf
    while depth >= 0:
        if depth == n:
            leaves += 1
            # left block, then the right block from the right end inwards
            nl = (n + 1) // 2
            for t in range(nl):
                order[t] = pick[2 * t]
            for t in range(n - nl):
                order[n - 1 - t] = pick[2 * t + 1]
            same = True
            for t in range(n):
                if w[order[t], 0] != w[t, 0] or w[order[t], 1] != w[t, 1]:
                    same = False
                    break
            if not same and _matches(
                order, w, V, tol, s, co, right, step_deg, x, z, slot, nb, line
            ):
                for t in range(n):
                    found_order[t] = order[t]
                return True, nodes, leaves
            depth -= 1
            _unplace(pick, used, placed, acc, lit, slot, soff, si, sj, C, L, depth, r0)
            nxt[depth] = pick[depth] + 1
            continue
        k = nxt[depth]
        while k < n and used[k]:
            k += 1
        if k >= n:
            depth -= 1
            if depth >= 0:
                _unplace(pick, used, placed, acc, lit, slot, soff, si, sj, C, L, depth, r0)
                nxt[depth] = pick[depth] + 1
            continue
        nodes += 1
        if nodes > max_nodes:
            return False, nodes, leaves
        side = depth % 2
        t = depth // 2  # position in that side's block
        # facet k at position t of its side, from that side's vertex t: c per direction past 90°
        # (the horizon so far: H[side, t], raised by the facet's start vertex), checked as it is
        # computed; nothing is added to the sums unless every check passes
        x0, z0 = X[side, t], Z[side, t]
        x1, z1 = x0 + wm[side, k, 0], z0 + wm[side, k, 1]
        b = slot[k]
        complete = placed[side, b] + 1 == slot_total[b]
        fine = True
        for r in range(nr):
            i = r0 + r
            uk = x0 * s[i] - z0 * co[i]
            h = H[side, t, r]
            if uk > h:
                h = uk
            c = _boundary(h, uk, (x1 * s[i] - z1 * co[i]) - uk, 1.0)
            C[depth, r] = c
            if complete and need[side, b, r] - (lit[side, b, r] + L[k] * (1.0 - c)) > tol:
                fine = False
                break
        if fine:
            for q in range(soff[side, b], soff[side, b + 1]):
                ci = C[depth, si[q] - r0]
                cj = C[depth, sj[q] - r0]
                v = 1.0 - (ci if ci > cj else cj)
                d = acc[q] + (L[k] * v if v > 0.0 else 0.0) - st[q]
                if d > tol or (complete and d < -tol):
                    fine = False
                    break
        if not fine:
            nxt[depth] = k + 1
            continue
        # placed: its sums, and the horizon for the next facet of this side
        placed[side, b] += 1
        pick[depth] = k
        used[k] = True
        for r in range(nr):
            lit[side, b, r] += L[k] * (1.0 - C[depth, r])
            i = r0 + r
            uk = x0 * s[i] - z0 * co[i]
            h = H[side, t, r]
            H[side, t + 1, r] = uk if uk > h else h
        for q in range(soff[side, b], soff[side, b + 1]):
            ci = C[depth, si[q] - r0]
            cj = C[depth, sj[q] - r0]
            v = 1.0 - (ci if ci > cj else cj)
            if v > 0.0:
                acc[q] += L[k] * v
        X[side, t + 1] = x1
        Z[side, t + 1] = z1
        depth += 1
        nxt[depth] = 0
    return False, nodes, leaves


@njit(cache=True, nogil=True)
def _matches(order, w, V, tol, s, co, right, step_deg, x, z, slot, nb, line):
    """Is V of the facets ``w`` in ``order`` (from (0, 0)) within ``tol`` of ``V`` at every
    sample? Only the facets' bins can differ from zero, in both (the same facets, the same
    bins), so only their lines are computed — with grid_scatter's arithmetic, facets summed in
    profile order — and compared, stopping at the first difference."""
    n = order.size
    g = s.size
    x[0] = 0.0
    z[0] = 0.0
    for t in range(n):
        x[t + 1] = x[t] + w[order[t], 0]
        z[t + 1] = z[t] + w[order[t], 1]
    cT = lit_boundaries(x, z, s, co, right, False, x[n] - x[0])
    mb = np.empty(nb, np.int64)
    for b in range(nb):
        for i in range(g):
            line[b, i] = 0.0
    for t in range(n):
        dx = x[t + 1] - x[t]
        dz = z[t + 1] - z[t]
        m = np.int64(np.floor(2.0 * np.degrees(np.arctan2(dx, -dz)) / step_deg + 0.5 + 1e-9))
        L = np.hypot(dx, dz)
        b = slot[order[t]]
        mb[b] = m
        for i in range(g):
            j = m - i - 2
            if 0 <= j < g:
                line[b, i] += L * _both_lit(cT[t, i], right[i], cT[t, j], right[j])
    for b in range(nb):
        for i in range(g):
            j = mb[b] - i - 2
            if 0 <= j < g and abs(line[b, i] - V[i, j]) > tol:
                return False
    return True


@njit(cache=True, nogil=True)
def _unplace(pick, used, placed, acc, lit, slot, soff, si, sj, C, L, depth, r0):
    """Take the facet placed at ``depth`` out again (its contributions off its side's sums)."""
    side = depth % 2
    k = pick[depth]
    b = slot[k]
    placed[side, b] -= 1
    used[k] = False
    for r in range(lit.shape[2]):
        lit[side, b, r] -= L[k] * (1.0 - C[depth, r])
    for q in range(soff[side, b], soff[side, b + 1]):
        ci = C[depth, si[q] - r0]
        cj = C[depth, sj[q] - r0]
        v = 1.0 - (ci if ci > cj else cj)
        if v > 0.0:
            acc[q] -= L[k] * v
    if placed[side, b] == 0:
        for q in range(soff[side, b], soff[side, b + 1]):
            acc[q] = 0.0  # no rounding left over from the sums
        for r in range(lit.shape[2]):
            lit[side, b, r] = 0.0


def prefix_samples(m: np.ndarray, V: np.ndarray, r0: int):
    """The per-bin sample lists of :func:`search_other_order` for facets of half-vector bins
    ``m`` (h = m·s/2) on the grid ``V`` (G, G): (slot, slot_total, soff, si, sj, st, need),
    the profile's samples with both indices ≥ r0 first, then its mirror's."""
    g = V.shape[0]
    bins, slot = np.unique(m, return_inverse=True)
    total = np.bincount(slot, minlength=bins.size).astype(np.int64)
    # the mirror: bin m -> 2(G + 1) - m, V[i, j] -> V[G-1-i, G-1-j]
    sides = ((bins, V), (2 * (g + 1) - bins, V[::-1, ::-1]))
    si, sj, st, off = [], [], [], [0]
    soff = np.zeros((2, bins.size + 1), np.int64)
    need = np.zeros((2, bins.size, g - r0))
    for side, (mb_all, Vs) in enumerate(sides):
        soff[side, 0] = off[-1]
        for b, mb in enumerate(mb_all):
            # V is symmetric: a direction's largest sample, whichever of the two angles it is
            i = np.arange(r0, g)
            j = mb - i - 2
            ok = (j >= 0) & (j < g)
            need[side, b, i[ok] - r0] = Vs[i[ok], j[ok]]
            i = np.arange(r0, g)
            j = mb - i - 2
            ok = (j >= r0) & (j < g)
            si.append(i[ok])
            sj.append(j[ok])
            st.append(Vs[i[ok], j[ok]])
            off.append(off[-1] + int(ok.sum()))
            soff[side, b + 1] = off[-1]
    return (
        slot.astype(np.int64),
        total,
        soff,
        np.concatenate(si).astype(np.int64),
        np.concatenate(sj).astype(np.int64),
        np.ascontiguousarray(np.concatenate(st), dtype=float),
        need,
    )
