"""The join search of estimation/join.py, compiled (numba).

The same depth-first search, rule for rule and in the same order, as the pure-Python reference in
tests/reference/join_search.py (``join_search`` below; tests/estimation/test_join_kernel.py
compares the two on generated sections). The Python version builds an immutable state object per
placement; here a state is a *slot* of a pool of fixed-size arrays, allocated last-in first-out: a
search frame frees every slot it took when it returns, so the pool never holds more than the states
along the current path and their replays (``pool_slots`` bounds it; should it ever overflow, the
caller searches again with a bigger pool).

A slot holds, for the prefix of placements it stands for: the faces placed (``order``), their
extensions δ (NaN: end hidden, still open), where the hidden part is (``hidden``: 0 none,
1 start, 2 end), the filler placed before each (``gap``, NaN: none), the index of each start
vertex, the vertices and their rigid groups, the right half-planes (one entry per face: its
anchor, not its rows — the rows are the face's own, shifted), the pending right occluders (and
for double-shadow readings their alternative targets), misses, the open faces and the parent
slot.

Distances are in the unit of the faces' lengths; angles enter only through the unit vectors.
"""

from __future__ import annotations

import math
import time

import numpy as np
from numba import njit, objmode

MAX_OPEN = 3  # join_search._MAX_OPEN

# ctl: the search's counters
NODES, STOP, EXHAUSTED, NOUT, TOP, OVERFLOW = 0, 1, 2, 3, 4, 5
# par: its parameters
P_N, P_MAXJ, P_MAXN, P_ALLOW, P_GAPS, P_CAP, P_MINGAPS, P_EITHER = 0, 1, 2, 3, 4, 5, 6, 7

# the face tables (fz)
F_UNIT, F_LEN, F_TOL, F_PART = 0, 1, 2, 3
F_R, F_ROFF, F_L, F_LOFF, F_ER, F_EL, F_EOFF = 4, 5, 6, 7, 8, 9, 10
F_RH, F_RHOFF, F_LH, F_LHOFF, F_SUMS, F_NPART, F_RAY = 11, 12, 13, 14, 15, 16, 17
# "left-like" rows: a face's left occluders, then its "either" occluders' left readings
F_LL, F_LLOFF, F_SCALE = 18, 19, 20

# the pool (pl)
S_ORDER, S_DELTA, S_HIDDEN, S_GAP, S_START = 0, 1, 2, 3, 4
S_PTS, S_GRP, S_HF, S_HRA, S_HG = 5, 6, 7, 8, 9
S_PF, S_PI, S_ALT, S_OPENS, S_SC = 10, 11, 12, 13, 14
# scalars of a slot (S_SC columns)
C_T, C_NV, C_NP, C_NALT, C_NH, C_MISS, C_NOPEN, C_PARENT = 0, 1, 2, 3, 4, 5, 6, 7

KIND_PLAIN, KIND_GAP, KIND_CLOSE = 0, 1, 2


def pool_slots(n: int) -> int:
    """Slots the search can need for n faces: per frame (depth <= n + 1) one closed-at-zero replay
    and, per option, a placement, a pair replay, up to MAX_OPEN closing replays and a filler
    replay, each <= n + 1 placements; with a margin."""
    return 8 * (n + 1) * (n + 2) + 16


def make_pool(cap: int, n: int, vmax: int, pmax: int, amax: int):
    return (
        np.empty((cap, n), np.int64),
        np.empty((cap, n)),
        np.empty((cap, n), np.int64),
        np.empty((cap, n, 2)),
        np.empty((cap, n), np.int64),
        np.empty((cap, vmax, 2)),
        np.empty((cap, vmax), np.int64),
        np.empty((cap, n), np.int64),
        np.empty((cap, n, 2)),
        np.empty((cap, n), np.int64),
        np.empty((cap, pmax, 3)),
        np.empty((cap, pmax, 3), np.int64),
        np.empty((cap, amax, 2)),
        np.empty((cap, MAX_OPEN), np.int64),
        np.zeros((cap, 8), np.int64),
    )


@njit(cache=True)
def _alloc(ctl, par):
    s = ctl[TOP]
    if s >= par[P_CAP]:
        ctl[OVERFLOW] = 1
        ctl[STOP] = 1
        return -1
    ctl[TOP] = s + 1
    return s


@njit(cache=True)
def _copy(pl, src, dst):
    sc = pl[S_SC]
    t = sc[src, C_T]
    nv = sc[src, C_NV]
    npd = sc[src, C_NP]
    na = sc[src, C_NALT]
    nh = sc[src, C_NH]
    for k in range(t):
        pl[S_ORDER][dst, k] = pl[S_ORDER][src, k]
        pl[S_DELTA][dst, k] = pl[S_DELTA][src, k]
        pl[S_HIDDEN][dst, k] = pl[S_HIDDEN][src, k]
        pl[S_GAP][dst, k, 0] = pl[S_GAP][src, k, 0]
        pl[S_GAP][dst, k, 1] = pl[S_GAP][src, k, 1]
        pl[S_START][dst, k] = pl[S_START][src, k]
    for k in range(nv):
        pl[S_PTS][dst, k, 0] = pl[S_PTS][src, k, 0]
        pl[S_PTS][dst, k, 1] = pl[S_PTS][src, k, 1]
        pl[S_GRP][dst, k] = pl[S_GRP][src, k]
    for k in range(nh):
        pl[S_HF][dst, k] = pl[S_HF][src, k]
        pl[S_HRA][dst, k, 0] = pl[S_HRA][src, k, 0]
        pl[S_HRA][dst, k, 1] = pl[S_HRA][src, k, 1]
        pl[S_HG][dst, k] = pl[S_HG][src, k]
    for k in range(npd):
        for j in range(3):
            pl[S_PF][dst, k, j] = pl[S_PF][src, k, j]
            pl[S_PI][dst, k, j] = pl[S_PI][src, k, j]
    for k in range(na):
        pl[S_ALT][dst, k, 0] = pl[S_ALT][src, k, 0]
        pl[S_ALT][dst, k, 1] = pl[S_ALT][src, k, 1]
    for k in range(sc[src, C_NOPEN]):
        pl[S_OPENS][dst, k] = pl[S_OPENS][src, k]
    for j in range(8):
        sc[dst, j] = sc[src, j]


@njit(cache=True)
def _hp_ok(fz, pl, s, px, pz, g):
    """No right half-plane of group g (u(P) >= u_B) broken by the vertex (px, pz)."""
    rh = fz[F_RH]
    rhoff = fz[F_RHOFF]
    tol = fz[F_TOL]
    for k in range(pl[S_SC][s, C_NH]):
        if pl[S_HG][s, k] != g:
            continue
        f = pl[S_HF][s, k]
        rax = pl[S_HRA][s, k, 0]
        raz = pl[S_HRA][s, k, 1]
        for r in range(rhoff[f], rhoff[f + 1]):
            h0 = rh[r, 0]
            h1 = rh[r, 1]
            ub = rh[r, 2] + rax * h0 - raz * h1
            u = px * h0 - pz * h1
            if u < ub - tol[f]:
                return False
    return True


@njit(cache=True)
def _vertex_ok(fz, pl, s, px, pz, g, misses):
    """join_search._vertex_ok on slot s in place: (ok, misses); the pending occluders the vertex
    meets (or passes: a miss) leave the slot's list."""
    if not _hp_ok(fz, pl, s, px, pz, g):
        return False, misses
    pf = pl[S_PF]
    pi = pl[S_PI]
    alt = pl[S_ALT]
    j = 0
    for k in range(pl[S_SC][s, C_NP]):
        x = pf[s, k, 0]
        z = pf[s, k, 1]
        tol = pf[s, k, 2]
        keep = True
        if pi[s, k, 0] == g:
            a0 = pi[s, k, 1]
            an = pi[s, k, 2]
            if math.hypot(px - x, pz - z) <= tol:
                keep = False
            elif an < 0:
                if px > x + tol:
                    misses += 1
                    keep = False
            else:
                mn = np.inf
                mx = x
                for a in range(a0, a0 + an):
                    d = math.hypot(px - alt[s, a, 0], pz - alt[s, a, 1])
                    if d < mn:
                        mn = d
                    if alt[s, a, 0] > mx:
                        mx = alt[s, a, 0]
                if mn <= tol:
                    keep = False
                elif px > mx + tol:
                    misses += 1
                    keep = False
        if keep:
            if j != k:
                for c in range(3):
                    pf[s, j, c] = pf[s, k, c]
                    pi[s, j, c] = pi[s, k, c]
            j += 1
    pl[S_SC][s, C_NP] = j
    return True, misses


@njit(cache=True)
def _near(pl, s, nv_before, g, tx, tz, tol):
    """A vertex of group g among the first nv_before of slot s within tol of (tx, tz)."""
    mn = np.inf
    for k in range(nv_before):
        if pl[S_GRP][s, k] == g:
            d = math.hypot(pl[S_PTS][s, k, 0] - tx, pl[S_PTS][s, k, 1] - tz)
            if d < mn:
                mn = d
    return mn <= tol


@njit(cache=True)
def _free_top(ctl, s):
    ctl[TOP] = s


@njit(cache=True)
def _place(fz, pl, ctl, par, src, f, d, side, gx, gy):
    """join_search._place: face f after slot src, extension d (NaN: end open), hidden ``side``, a
    filler (gx, gy) before it (NaN: none). The new slot, or -1 if a constraint breaks."""
    allow = par[P_ALLOW]
    dst = _alloc(ctl, par)
    if dst < 0:
        return -1
    _copy(pl, src, dst)
    sc = pl[S_SC]
    pts = pl[S_PTS]
    grp = pl[S_GRP]
    t = sc[dst, C_T]
    nv = sc[dst, C_NV]
    g = grp[dst, nv - 1]
    e0 = fz[F_UNIT][f, 0]
    e1 = fz[F_UNIT][f, 1]
    tol = fz[F_TOL][f]
    misses = sc[dst, C_MISS]
    has_gap = not math.isnan(gx)
    if has_gap:
        Gx = pts[dst, nv - 1, 0] + gx
        Gz = pts[dst, nv - 1, 1] + gy
        ok, misses = _vertex_ok(fz, pl, dst, Gx, Gz, g, misses)
        if not ok:
            _free_top(ctl, dst)
            return -1
        pts[dst, nv, 0] = Gx
        pts[dst, nv, 1] = Gz
        grp[dst, nv] = g
        nv += 1
    Sx = pts[dst, nv - 1, 0]
    Sz = pts[dst, nv - 1, 1]
    s_index = nv - 1
    n_earlier = 0
    for k in range(nv - 1):
        if grp[dst, k] == g:
            n_earlier += 1
    dd = 0.0 if math.isnan(d) else d
    if side == 1:
        lax = Sx + dd * e0
        laz = Sz + dd * e1
    else:
        lax = Sx
        laz = Sz
    lh = fz[F_LH]
    lhoff = fz[F_LHOFF]
    if lhoff[f + 1] > lhoff[f] and n_earlier:
        for k in range(nv - 1):
            if grp[dst, k] != g:
                continue
            dx = pts[dst, k, 0] - lax
            dz = pts[dst, k, 1] - laz
            for r in range(lhoff[f], lhoff[f + 1]):
                u = dx * lh[r, 0] - dz * lh[r, 1]
                if u > lh[r, 2] + tol:
                    _free_top(ctl, dst)
                    return -1
    lq = fz[F_L]
    loff = fz[F_LOFF]
    for r in range(loff[f], loff[f + 1]):
        if not _near(pl, dst, nv - 1, g, lax + lq[r, 0], laz + lq[r, 1], tol):
            misses += 1
    if misses > allow:
        _free_top(ctl, dst)
        return -1
    if math.isnan(d):
        endx = 0.0
        endz = 0.0
        g_end = g + 1
        pl[S_OPENS][dst, sc[dst, C_NOPEN]] = t
        sc[dst, C_NOPEN] += 1
    else:
        Lf = fz[F_LEN][f] + d
        endx = Sx + Lf * e0
        endz = Sz + Lf * e1
        g_end = g
    if side == 2:
        rax = endx - dd * e0
        raz = endz - dd * e1
    else:
        rax = endx
        raz = endz
    ok, misses = _vertex_ok(fz, pl, dst, endx, endz, g_end, misses)
    if not ok or misses > allow:
        _free_top(ctl, dst)
        return -1
    if not math.isnan(d):
        pf = pl[S_PF]
        pi = pl[S_PI]
        rq = fz[F_R]
        roff = fz[F_ROFF]
        for r in range(roff[f], roff[f + 1]):
            j = sc[dst, C_NP]
            pf[dst, j, 0] = rax + rq[r, 0]
            pf[dst, j, 1] = raz + rq[r, 1]
            pf[dst, j, 2] = tol
            pi[dst, j, 0] = g_end
            pi[dst, j, 1] = 0
            pi[dst, j, 2] = -1
            sc[dst, C_NP] = j + 1
        er = fz[F_ER]
        el = fz[F_EL]
        eoff = fz[F_EOFF]
        n0 = -e1
        n1 = e0
        alt = pl[S_ALT]
        for r in range(eoff[f], eoff[f + 1]):
            if _near(pl, dst, nv - 1, g, lax + el[r, 0], laz + el[r, 1], tol):
                continue
            qx = rax + er[r, 0]
            qz = raz + er[r, 1]
            j = sc[dst, C_NP]
            pf[dst, j, 0] = qx
            pf[dst, j, 1] = qz
            pf[dst, j, 2] = tol
            pi[dst, j, 0] = g_end
            if n_earlier == 0:
                pi[dst, j, 1] = 0
                pi[dst, j, 2] = -1
            else:  # join_search._double_shadow_targets
                a0 = sc[dst, C_NALT]
                na = 0
                for k in range(nv - 1):
                    if grp[dst, k] != g:
                        continue
                    r0 = pts[dst, k, 0] - lax
                    r1 = pts[dst, k, 1] - laz
                    a = r0 * e0 + r1 * e1
                    b = r0 * n0 + r1 * n1
                    alt[dst, a0 + na, 0] = qx + (a * e0 - b * n0)
                    alt[dst, a0 + na, 1] = qz + (a * e1 - b * n1)
                    na += 1
                pi[dst, j, 1] = a0
                pi[dst, j, 2] = na
                sc[dst, C_NALT] = a0 + na
            sc[dst, C_NP] = j + 1
        if fz[F_RHOFF][f + 1] > fz[F_RHOFF][f]:
            h = sc[dst, C_NH]
            pl[S_HF][dst, h] = f
            pl[S_HRA][dst, h, 0] = rax
            pl[S_HRA][dst, h, 1] = raz
            pl[S_HG][dst, h] = g_end
            sc[dst, C_NH] = h + 1
    pl[S_ORDER][dst, t] = f
    pl[S_DELTA][dst, t] = d
    pl[S_HIDDEN][dst, t] = side
    pl[S_GAP][dst, t, 0] = gx
    pl[S_GAP][dst, t, 1] = gy
    pl[S_START][dst, t] = s_index
    pts[dst, nv, 0] = endx
    pts[dst, nv, 1] = endz
    grp[dst, nv] = g_end
    sc[dst, C_NV] = nv + 1
    sc[dst, C_T] = t + 1
    sc[dst, C_MISS] = misses
    sc[dst, C_PARENT] = src
    return dst


@njit(cache=True)
def _ancestor(pl, s, t):
    sc = pl[S_SC]
    while s >= 0 and sc[s, C_T] > t:
        s = sc[s, C_PARENT]
    if s >= 0 and sc[s, C_T] == t:
        return s
    return 0  # the empty state (slot 0)


@njit(cache=True)
def _replay(fz, pl, ctl, par, s, delta, hidden, gaps, start):
    """join_search._replay: re-place slot s's faces from slot ``start`` on with these extensions,
    hidden sides and fillers."""
    cur = start
    for k in range(pl[S_SC][start, C_T], pl[S_SC][s, C_T]):
        cur = _place(
            fz, pl, ctl, par, cur, pl[S_ORDER][s, k], delta[k], hidden[k], gaps[k, 0], gaps[k, 1]
        )
        if cur < 0:
            return -1
    return cur


@njit(cache=True)
def _closed(fz, pl, ctl, par, s, t_open, d_open, gx, gy):
    """The prefix of s with the open face t_open closed at δ = d_open (and a filler (gx, gy)
    placed after it, unless NaN)."""
    t = pl[S_SC][s, C_T]
    delta = pl[S_DELTA][s, :t].copy()
    delta[t_open] = d_open
    gaps = pl[S_GAP][s, :t].copy()
    if not math.isnan(gx):
        gaps[t_open + 1, 0] = gx
        gaps[t_open + 1, 1] = gy
    return _replay(fz, pl, ctl, par, s, delta, pl[S_HIDDEN][s, :t], gaps, _ancestor(pl, s, t_open))


@njit(cache=True)
def _open_t(pl, s):
    return pl[S_OPENS][s, pl[S_SC][s, C_NOPEN] - 1]


@njit(cache=True)
def _used_gaps(pl, s):
    c = 0
    for k in range(pl[S_SC][s, C_T]):
        if not math.isnan(pl[S_GAP][s, k, 0]):
            c += 1
    return c


@njit(cache=True)
def _n_right_like(fz, f):
    """How many places face f's right side sees an occluder: its right occluders, then the
    right readings of its "either" ones."""
    return (fz[F_ROFF][f + 1] - fz[F_ROFF][f]) + (fz[F_EOFF][f + 1] - fz[F_EOFF][f])


@njit(cache=True)
def _right_like(fz, f, i):
    """Place i of face f's right-like occluders (relative to its end)."""
    nr = fz[F_ROFF][f + 1] - fz[F_ROFF][f]
    if i < nr:
        r = fz[F_ROFF][f] + i
        return fz[F_R][r, 0], fz[F_R][r, 1]
    r = fz[F_EOFF][f] + i - nr
    return fz[F_ER][r, 0], fz[F_ER][r, 1]


@njit(cache=True)
def _try_close(fz, pl, s):
    """join_search._try_close: δ of the innermost open face (NaN: none)."""
    sc = pl[S_SC]
    pts = pl[S_PTS]
    grp = pl[S_GRP]
    t_open = _open_t(pl, s)
    f = pl[S_ORDER][s, t_open]
    g_open = grp[s, pl[S_START][s, t_open]] + 1
    nv = sc[s, C_NV]
    if grp[s, nv - 1] != g_open:
        return np.nan
    # the vertices of the group newest first, then the group's plain pending occluders
    m = 0
    offs = np.empty((nv + sc[s, C_NP], 2))
    for k in range(nv - 1, -1, -1):
        if grp[s, k] == g_open:
            offs[m, 0] = pts[s, k, 0]
            offs[m, 1] = pts[s, k, 1]
            m += 1
    for k in range(sc[s, C_NP]):
        if pl[S_PI][s, k, 0] == g_open and pl[S_PI][s, k, 2] < 0:
            offs[m, 0] = pl[S_PF][s, k, 0]
            offs[m, 1] = pl[S_PF][s, k, 1]
            m += 1
    e0 = fz[F_UNIT][f, 0]
    e1 = fz[F_UNIT][f, 1]
    L = fz[F_LEN][f]
    tol = fz[F_TOL][f]
    for i in range(_n_right_like(fz, f)):
        qx, qz = _right_like(fz, f, i)
        for k in range(m):
            r0 = (L * e0 + qx) - offs[k, 0]
            r1 = (L * e1 + qz) - offs[k, 1]
            along = r0 * e0 + r1 * e1
            perp = abs(r0 * e1 - r1 * e0)
            dlt = along - L
            if perp <= tol and dlt >= -tol:
                return max(dlt, 0.0)
    return np.nan


@njit(cache=True)
def _try_close_pair(fz, pl, s, f):
    """join_search._try_close_pair: (found, δ_a, δ_f)."""
    sc = pl[S_SC]
    t_open = _open_t(pl, s)
    a = pl[S_ORDER][s, t_open]
    nv = sc[s, C_NV]
    grp = pl[S_GRP]
    if grp[s, nv - 1] != grp[s, pl[S_START][s, t_open]] + 1:
        return False, 0.0, 0.0
    ea0 = fz[F_UNIT][a, 0]
    ea1 = fz[F_UNIT][a, 1]
    ef0 = fz[F_UNIT][f, 0]
    ef1 = fz[F_UNIT][f, 1]
    det = ea0 * ef1 - ea1 * ef0
    if abs(det) < 1e-9:
        return False, 0.0, 0.0
    ox = pl[S_PTS][s, nv - 1, 0]
    oz = pl[S_PTS][s, nv - 1, 1]
    tol = max(fz[F_TOL][a], fz[F_TOL][f])
    for i in range(_n_right_like(fz, a)):
        qx, qz = _right_like(fz, a, i)
        r0 = qx - ox
        r1 = qz - oz
        da = (r0 * ef1 - r1 * ef0) / det
        df = (ea0 * r1 - ea1 * r0) / det
        if da >= -tol and df >= -tol and (da > tol or df > tol):
            return True, max(da, 0.0), max(df, 0.0)
    return False, 0.0, 0.0


@njit(cache=True)
def _gap_closes(fz, pl, s):
    """join_search._gap_closes: filler vectors (m, 2)."""
    sc = pl[S_SC]
    t_open = _open_t(pl, s)
    f = pl[S_ORDER][s, t_open]
    t = sc[s, C_T]
    if t_open + 1 >= t or not math.isnan(pl[S_GAP][s, t_open + 1, 0]):
        return np.empty((0, 2))
    grp = pl[S_GRP]
    nv = sc[s, C_NV]
    g_open = grp[s, pl[S_START][s, t_open]] + 1
    if grp[s, nv - 1] != g_open:
        return np.empty((0, 2))
    out = np.empty((_n_right_like(fz, f) * nv, 2))
    m = 0
    tol = fz[F_TOL][f]
    for i in range(_n_right_like(fz, f)):
        qx, qz = _right_like(fz, f, i)
        for k in range(nv):
            if grp[s, k] != g_open:
                continue
            g0 = qx - pl[S_PTS][s, k, 0]
            g1 = qz - pl[S_PTS][s, k, 1]
            if g0 > tol:
                out[m, 0] = g0
                out[m, 1] = g1
                m += 1
    return out[:m]


@njit(cache=True)
def _left_meetings(fz, pl, s, f, either):
    """join_search._left_meetings: (a, offsets (m, 2)); a = -1 when the current group is not a's.
    ``either``: the left-like rows (left occluders and "either" left readings)."""
    sc = pl[S_SC]
    grp = pl[S_GRP]
    pts = pl[S_PTS]
    t_a = _open_t(pl, s)
    a = pl[S_ORDER][s, t_a]
    i_a = pl[S_START][s, t_a]
    nv = sc[s, C_NV]
    if grp[s, nv - 1] != grp[s, i_a] + 1:
        return -1, np.empty((0, 2))
    La = fz[F_LEN][a]
    bx = (pts[s, i_a, 0] + La * fz[F_UNIT][a, 0]) + pts[s, nv - 1, 0]
    bz = (pts[s, i_a, 1] + La * fz[F_UNIT][a, 1]) + pts[s, nv - 1, 1]
    rows = fz[F_LL] if either else fz[F_L]
    roff = fz[F_LLOFF] if either else fz[F_LOFF]
    lo = roff[f]
    nl = roff[f + 1] - lo
    out = np.empty((nl * (i_a + 1), 2))
    m = 0
    for r in range(lo, lo + nl):
        for k in range(i_a + 1):
            if grp[s, k] != grp[s, i_a]:
                continue
            out[m, 0] = (pts[s, k, 0] - bx) - rows[r, 0]
            out[m, 1] = (pts[s, k, 1] - bz) - rows[r, 1]
            m += 1
    return a, out[:m]


@njit(cache=True)
def _close_options(fz, pl, s, f, either):
    """join_search._close_options: (δ_a, δ_f) pairs (m, 2)."""
    a, offsets = _left_meetings(fz, pl, s, f, either)
    if a < 0:
        return np.empty((0, 2))
    tol = max(fz[F_TOL][a], fz[F_TOL][f])
    ea0 = fz[F_UNIT][a, 0]
    ea1 = fz[F_UNIT][a, 1]
    ef0 = fz[F_UNIT][f, 0]
    ef1 = fz[F_UNIT][f, 1]
    det = ea0 * ef1 - ea1 * ef0
    solvable = fz[F_PART][f] and abs(det) >= 1e-9
    out = np.empty((len(offsets), 2))
    m = 0
    for k in range(len(offsets)):
        r0 = offsets[k, 0]
        r1 = offsets[k, 1]
        if solvable:
            da = (r0 * ef1 - r1 * ef0) / det
            df = (ea0 * r1 - ea1 * r0) / det
            if da >= -tol and df >= -tol:
                out[m, 0] = max(da, 0.0)
                out[m, 1] = max(df, 0.0)
                m += 1
            continue
        along = r0 * ea0 + r1 * ea1
        perp = abs(r0 * ea1 - r1 * ea0)
        if perp <= tol and along >= -tol:
            out[m, 0] = max(along, 0.0)
            out[m, 1] = 0.0
            m += 1
    return out[:m]


@njit(cache=True)
def _close_gap_options(fz, pl, s, f):
    """join_search._close_gap_options: filler vectors (m, 2)."""
    t_open = _open_t(pl, s)
    t = pl[S_SC][s, C_T]
    if t_open + 1 < t and not math.isnan(pl[S_GAP][s, t_open + 1, 0]):
        return np.empty((0, 2))
    a, offsets = _left_meetings(fz, pl, s, f, False)
    if a < 0:
        return np.empty((0, 2))
    keep = offsets[:, 0] > fz[F_TOL][f]
    return offsets[keep]


@njit(cache=True)
def _n_targets(pl, s, k):
    """How many places pending occluder k of slot s can be met: its own, and for a
    double-shadow reading its alternatives."""
    an = pl[S_PI][s, k, 2]
    return 1 if an < 0 else 1 + an


@njit(cache=True)
def _target(pl, s, k, i):
    """Place i of pending occluder k of slot s (0: its own position)."""
    if i == 0:
        return pl[S_PF][s, k, 0], pl[S_PF][s, k, 1]
    a = pl[S_PI][s, k, 1] + i - 1
    return pl[S_ALT][s, a, 0], pl[S_ALT][s, a, 1]


@njit(cache=True)
def _unreachable(fz, pl, s, rmask, n):
    """join_search._SubsetReach.unreachable: pending occluders of the current group that no
    subset of the remaining faces can reach."""
    sc = pl[S_SC]
    nv = sc[s, C_NV]
    g = pl[S_GRP][s, nv - 1]
    endx = pl[S_PTS][s, nv - 1, 0]
    endz = pl[S_PTS][s, nv - 1, 1]
    sums = fz[F_SUMS]
    npart = fz[F_NPART]
    ray = fz[F_RAY]
    cone = npart[rmask] >= 2
    misses = 0
    for k in range(sc[s, C_NP]):
        if pl[S_PI][s, k, 0] != g:
            continue
        tol = pl[S_PF][s, k, 2]
        ok = False
        for i in range(_n_targets(pl, s, k)):
            if cone:
                ok = True
                break
            tx, tz = _target(pl, s, k, i)
            sub = rmask
            while True:
                wx = (tx - endx) - sums[sub, 0]
                wz = (tz - endz) - sums[sub, 1]
                if npart[sub] == 0:
                    hit = math.hypot(wx, wz) <= tol
                else:
                    along = wx * ray[sub, 0] + wz * ray[sub, 1]
                    perp = abs(wx * ray[sub, 1] - wz * ray[sub, 0])
                    hit = perp <= tol and along >= -tol
                if hit:
                    ok = True
                    break
                if sub == 0:
                    break
                sub = (sub - 1) & rmask
            if ok:
                break
        if not ok:
            misses += 1
    return misses


@njit(cache=True)
def _finish(fz, pl, ctl, par, s, out_order, out_ext, out_verts, out_nv, out_miss):
    n = par[P_N]
    cur = s
    while pl[S_SC][cur, C_NOPEN] > 0:
        cur = _closed(fz, pl, ctl, par, cur, _open_t(pl, cur), 0.0, np.nan, np.nan)
        if cur < 0:
            return
    sc = pl[S_SC]
    nv = sc[cur, C_NV]
    npd = sc[cur, C_NP]
    extra = False
    ex = 0.0
    ez = 0.0
    if par[P_GAPS] and npd and _used_gaps(pl, cur) < par[P_GAPS]:
        # a trailing filler: the profile ends at an unmet right occluder (or a reading of an
        # "either" one) that every unmet occluder agrees on
        g = pl[S_GRP][cur, nv - 1]
        limit = pl[S_PTS][cur, nv - 1, 0] + pl[S_PF][cur, 0, 2]
        tmp = _alloc(ctl, par)
        if tmp < 0:
            return
        for k in range(npd):
            if pl[S_PI][cur, k, 0] != g:
                continue
            for i in range(_n_targets(pl, cur, k)):
                tx, tz = _target(pl, cur, k, i)
                if tx <= limit:
                    continue
                _copy(pl, cur, tmp)
                ok, mis = _vertex_ok(fz, pl, tmp, tx, tz, g, 0)
                if ok and sc[tmp, C_NP] == 0 and mis == 0:
                    extra = True
                    ex = tx
                    ez = tz
                    break
            if extra:
                break
        _free_top(ctl, tmp)
        if extra:
            npd = 0
    m = sc[cur, C_MISS] + npd
    if m > par[P_ALLOW]:
        return
    nv_out = nv + 1 if extra else nv
    if nv_out - 1 - n < par[P_MINGAPS]:
        return
    lim = 1e-12 * fz[F_SCALE][0]
    for j in range(ctl[NOUT]):
        if out_nv[j] != nv_out:
            continue
        d = 0.0
        for i in range(nv_out):
            x = ex if i == nv else pl[S_PTS][cur, i, 0]
            z = ez if i == nv else pl[S_PTS][cur, i, 1]
            d = max(d, abs(out_verts[j, i, 0] - x), abs(out_verts[j, i, 1] - z))
        if d <= lim:
            return  # the same profile through another option: it would take a place of the cap
    k = ctl[NOUT]
    for j in range(n):
        f = pl[S_ORDER][cur, j]
        out_order[k, j] = f
        d = pl[S_DELTA][cur, j]
        out_ext[k, f] = 0.0 if math.isnan(d) else d
    for j in range(nv):
        out_verts[k, j, 0] = pl[S_PTS][cur, j, 0]
        out_verts[k, j, 1] = pl[S_PTS][cur, j, 1]
    if extra:
        out_verts[k, nv, 0] = ex
        out_verts[k, nv, 1] = ez
        nv += 1
    out_nv[k] = nv
    out_miss[k] = m
    ctl[NOUT] = k + 1
    if k + 1 >= par[P_MAXJ]:
        ctl[STOP] = 1


@njit(cache=True)
def _now():
    with objmode(now="float64"):
        now = time.perf_counter()
    return now


@njit(cache=True)
def _options(fz, pl, ctl, par, s, f, used, closed0, opt):
    """The ways to place face f after slot s, in join_search.search_joins's order, into ``opt``
    (rows: d, side, kind, t_open, δ_open, gx, gy, source slot). Returns (count, closed0): the
    state with its open face closed at δ = 0 is made once per node, when first needed."""
    sc = pl[S_SC]
    pts = pl[S_PTS]
    grp = pl[S_GRP]
    either = par[P_EITHER] != 0
    lq = fz[F_LL] if either else fz[F_L]  # the rows that place things ("lefts")
    loff = fz[F_LLOFF] if either else fz[F_LOFF]
    n_plain = fz[F_LOFF][f + 1] - fz[F_LOFF][f]  # of them, the face's own left occluders
    max_gaps = par[P_GAPS]
    t = sc[s, C_T]
    tol = fz[F_TOL][f]
    e0 = fz[F_UNIT][f, 0]
    e1 = fz[F_UNIT][f, 1]
    nl = loff[f + 1] - loff[f]
    nopen = sc[s, C_NOPEN]
    nv = sc[s, C_NV]
    m = 0
    opt[m, :] = np.nan
    opt[m, 0] = 0.0
    opt[m, 1] = 0
    opt[m, 2] = KIND_PLAIN
    m += 1
    if fz[F_PART][f] and nopen < MAX_OPEN:
        opt[m, :] = np.nan
        opt[m, 1] = 2
        opt[m, 2] = KIND_PLAIN
        m += 1
        Sx = pts[s, nv - 1, 0]
        Sz = pts[s, nv - 1, 1]
        gl = grp[s, nv - 1]
        for r in range(loff[f], loff[f + 1]):
            for k in range(nv - 1):
                if grp[s, k] != gl:
                    continue
                r0 = (pts[s, k, 0] - Sx) - lq[r, 0]
                r1 = (pts[s, k, 1] - Sz) - lq[r, 1]
                along = r0 * e0 + r1 * e1
                perp = abs(r0 * e1 - r1 * e0)
                if perp <= tol and along >= -tol:
                    opt[m, :] = np.nan
                    opt[m, 0] = max(along, 0.0)
                    opt[m, 1] = 1
                    opt[m, 2] = KIND_PLAIN
                    m += 1
        # a hidden start that the face's own occluders do not see: its end is the vertex a
        # pending right occluder of an earlier face waits for
        L = fz[F_LEN][f]
        for k in range(sc[s, C_NP]):
            if pl[S_PI][s, k, 0] != gl:
                continue
            for i in range(_n_targets(pl, s, k)):
                tx, tz = _target(pl, s, k, i)
                r0 = tx - Sx
                r1 = tz - Sz
                along = (r0 * e0 + r1 * e1) - L
                perp = abs(r0 * e1 - r1 * e0)
                if perp <= tol and along > tol:
                    opt[m, :] = np.nan
                    opt[m, 0] = along
                    opt[m, 1] = 1
                    opt[m, 2] = KIND_PLAIN
                    m += 1
    if nopen > 0 and nl > 0:
        t_open = _open_t(pl, s)
        co = _close_options(fz, pl, s, f, either)
        part = fz[F_PART][f]
        for k in range(len(co)):
            opt[m, :] = np.nan
            opt[m, 0] = co[k, 1] if part else 0.0
            opt[m, 1] = 1 if part else 0
            opt[m, 2] = KIND_CLOSE
            opt[m, 3] = t_open
            opt[m, 4] = co[k, 0]
            m += 1
        if max_gaps and used < max_gaps:
            cg = _close_gap_options(fz, pl, s, f)
            for k in range(len(cg)):
                opt[m, :] = np.nan
                opt[m, 0] = 0.0
                opt[m, 1] = 0
                opt[m, 2] = KIND_CLOSE
                opt[m, 3] = t_open
                opt[m, 4] = 0.0
                opt[m, 5] = cg[k, 0]
                opt[m, 6] = cg[k, 1]
                m += 1
    if max_gaps and t == 0 and nl > 0:
        for r in range(loff[f], loff[f + 1]):
            if -lq[r, 0] > tol:
                opt[m, :] = np.nan
                opt[m, 0] = 0.0
                opt[m, 1] = 0
                opt[m, 2] = KIND_GAP
                opt[m, 5] = -lq[r, 0]
                opt[m, 6] = -lq[r, 1]
                opt[m, 7] = s
                m += 1
    if max_gaps and t > 0 and nl > 0:
        if nopen > 0 and closed0 == -2:
            closed0 = _closed(fz, pl, ctl, par, s, _open_t(pl, s), 0.0, np.nan, np.nan)
        for b in range(2 if nopen > 0 else 1):
            gs = s if b == 0 else closed0
            if used >= max_gaps or gs < 0:
                continue
            gnv = sc[gs, C_NV]
            endx = pts[gs, gnv - 1, 0]
            endz = pts[gs, gnv - 1, 1]
            gg = grp[gs, gnv - 1]
            for r in range(loff[f], loff[f + 1]):
                for k in range(gnv):
                    if grp[gs, k] != gg:
                        continue
                    if r - loff[f] >= n_plain and k != gnv - 1:
                        continue  # an "either" left reading: from the current end only
                    gx = (pts[gs, k, 0] - lq[r, 0]) - endx
                    gy = (pts[gs, k, 1] - lq[r, 1]) - endz
                    if gx > tol:
                        opt[m, :] = np.nan
                        opt[m, 0] = 0.0
                        opt[m, 1] = 0
                        opt[m, 2] = KIND_GAP
                        opt[m, 5] = gx
                        opt[m, 6] = gy
                        opt[m, 7] = gs
                        m += 1
    if max_gaps and t > 0 and sc[s, C_NP] and nopen == 0 and used < max_gaps:
        endx = pts[s, nv - 1, 0]
        endz = pts[s, nv - 1, 1]
        gg = grp[s, nv - 1]
        for k in range(sc[s, C_NP]):
            x = pl[S_PF][s, k, 0]
            if pl[S_PI][s, k, 0] == gg and x > endx + pl[S_PF][s, k, 2]:
                opt[m, :] = np.nan
                opt[m, 0] = 0.0
                opt[m, 1] = 0
                opt[m, 2] = KIND_GAP
                opt[m, 5] = x - endx
                opt[m, 6] = pl[S_PF][s, k, 1] - endz
                opt[m, 7] = s
                m += 1
    return m, closed0


@njit(cache=True)
def _close_chain(fz, pl, ctl, par, nxt, c):
    """Close the open faces of nxt while their occluders meet later vertices (c: the first δ)."""
    sc = pl[S_SC]
    while not math.isnan(c) and nxt >= 0:
        nxt = _closed(fz, pl, ctl, par, nxt, _open_t(pl, nxt), c, np.nan, np.nan)
        if nxt >= 0 and sc[nxt, C_NOPEN] > 0:
            c = _try_close(fz, pl, nxt)
        else:
            c = np.nan
    return nxt


# a search frame's integer fields (fr columns)
FS, FPH, FBASE, FKEEP, FC0, FF, FO, FM, FNXT, FMARK, FGK, FGN = range(12)
# where a search frame resumes
PH_ENTER, PH_FACE, PH_OPTION, PH_PAIR, PH_GAPS, PH_CALL, PH_RETURNED = 0, 1, 2, 3, 4, 5, 6


@njit(cache=True)
def search(fz, pl, ctl, par, deadline, omax, gmax, out_order, out_ext, out_verts, out_nv, out_miss):
    """The depth-first search from the empty state (slot 0), with an explicit stack of frames
    (numba cannot cache recursive functions: numba issue 6061). A frame is one call of the
    reference's ``dfs``; ``phase`` says where it resumes after a child frame returns. Results go
    to the out_* arrays, counters to ctl."""
    n = par[P_N]
    max_gaps = par[P_GAPS]
    allow = par[P_ALLOW]
    sc = pl[S_SC]
    for j in range(8):
        sc[0, j] = 0
    sc[0, C_NV] = 1
    sc[0, C_PARENT] = -1
    pl[S_PTS][0, 0, 0] = 0.0
    pl[S_PTS][0, 0, 1] = 0.0
    pl[S_GRP][0, 0] = 0
    ctl[TOP] = 1
    dmax = n + 2  # a child frame has one face more than its parent
    fr = np.zeros((dmax, 12), np.int64)
    fr_c = np.zeros(dmax)
    fr_placed = np.zeros((dmax, n), np.bool_)
    fr_opt = np.empty((dmax, omax, 8))
    fr_gc = np.empty((dmax, gmax, 2))
    depth = 1
    fr[0, FS] = 0
    fr[0, FPH] = PH_ENTER
    while depth > 0 and not ctl[STOP]:
        d = depth - 1
        s = fr[d, FS]
        ph = fr[d, FPH]
        t = sc[s, C_T]
        if ph == PH_ENTER:
            fr[d, FBASE] = ctl[TOP]
            if t == n:
                _finish(fz, pl, ctl, par, s, out_order, out_ext, out_verts, out_nv, out_miss)
                ctl[TOP] = fr[d, FBASE]
                depth -= 1
                continue
            fr_placed[d, :] = False
            for k in range(t):
                fr_placed[d, pl[S_ORDER][s, k]] = True
            if sc[s, C_NP] and (max_gaps == 0 or _used_gaps(pl, s) >= max_gaps):
                # a pending occluder that no choice of the faces still to place can reach is a
                # miss already (no filler left to bridge to it)
                rmask = 0
                for k in range(n):
                    if not fr_placed[d, k]:
                        rmask |= 1 << k
                if sc[s, C_MISS] + _unreachable(fz, pl, s, rmask, n) > allow:
                    depth -= 1
                    continue
            fr[d, FC0] = -2
            fr[d, FKEEP] = fr[d, FBASE]
            fr[d, FF] = -1
            fr[d, FPH] = PH_FACE
            continue
        if ph == PH_FACE:
            f = fr[d, FF] + 1
            while f < n and fr_placed[d, f]:
                f += 1
            if f >= n:
                ctl[TOP] = fr[d, FBASE]
                depth -= 1
                continue
            fr[d, FF] = f
            ctl[NODES] += 1
            if ctl[NODES] > par[P_MAXN] or (
                deadline < np.inf and ctl[NODES] % 128 == 0 and _now() > deadline
            ):
                ctl[STOP] = 1
                ctl[EXHAUSTED] = 0
                break
            c0 = fr[d, FC0]
            m, c0new = _options(fz, pl, ctl, par, s, f, _used_gaps(pl, s), c0, fr_opt[d])
            if c0new != c0:
                fr[d, FC0] = c0new
                fr[d, FKEEP] = ctl[TOP]
            fr[d, FM] = m
            fr[d, FO] = 0
            fr[d, FPH] = PH_OPTION
            continue
        f = fr[d, FF]
        if ph == PH_OPTION:
            o = fr[d, FO]
            if o >= fr[d, FM]:
                fr[d, FPH] = PH_FACE
                continue
            opt = fr_opt[d, o]
            dd = opt[0]
            side = int(opt[1])
            kind = int(opt[2])
            fr[d, FPH] = PH_CALL
            if kind == KIND_GAP:
                fr[d, FNXT] = _place(fz, pl, ctl, par, int(opt[7]), f, dd, side, opt[5], opt[6])
            elif kind == KIND_CLOSE:
                t_open = int(opt[3])
                before = not math.isnan(opt[5]) and t_open + 1 == t  # the filler precedes f
                if before:
                    b_s = _closed(fz, pl, ctl, par, s, t_open, opt[4], np.nan, np.nan)
                else:
                    b_s = _closed(fz, pl, ctl, par, s, t_open, opt[4], opt[5], opt[6])
                if b_s < 0:
                    fr[d, FNXT] = -1
                elif before:
                    fr[d, FNXT] = _place(fz, pl, ctl, par, b_s, f, dd, side, opt[5], opt[6])
                else:
                    fr[d, FNXT] = _place(fz, pl, ctl, par, b_s, f, dd, side, np.nan, np.nan)
            else:
                nxt = _place(fz, pl, ctl, par, s, f, dd, side, np.nan, np.nan)
                fr[d, FNXT] = nxt
                if nxt >= 0 and sc[nxt, C_NOPEN] > 0 and _open_t(pl, nxt) < t:
                    c = _try_close(fz, pl, nxt)
                    fr_c[d] = c
                    fr[d, FPH] = PH_PAIR
                    if math.isnan(c) and fz[F_PART][f] and dd == 0.0 and side == 0:
                        # a groove with both walls partial: the open face's right occluder
                        # is this face's end, and both extensions follow from it
                        found, pa, pf_ = _try_close_pair(fz, pl, nxt, f)
                        if found:
                            tn = sc[nxt, C_T]
                            to = _open_t(pl, nxt)
                            delta = pl[S_DELTA][nxt, :tn].copy()
                            hidden = pl[S_HIDDEN][nxt, :tn].copy()
                            delta[to] = pa
                            delta[t] = pf_
                            hidden[t] = 1
                            fr[d, FMARK] = ctl[TOP]
                            dp = _replay(
                                fz,
                                pl,
                                ctl,
                                par,
                                nxt,
                                delta,
                                hidden,
                                pl[S_GAP][nxt, :tn],
                                _ancestor(pl, nxt, to),
                            )
                            if dp >= 0:
                                fr[depth, FS] = dp
                                fr[depth, FPH] = PH_ENTER
                                depth += 1
                                continue
                            ctl[TOP] = fr[d, FMARK]
                    ph = PH_PAIR
                    fr[d, FMARK] = ctl[TOP]
                else:
                    continue
        if ph == PH_PAIR:
            # back from the pair's frame (or none): close the open faces, then the fillers
            ctl[TOP] = fr[d, FMARK]
            nxt = _close_chain(fz, pl, ctl, par, fr[d, FNXT], fr_c[d])
            fr[d, FNXT] = nxt
            fr[d, FGK] = 0
            fr[d, FGN] = 0
            if (
                nxt >= 0
                and sc[nxt, C_NOPEN] > 0
                and _open_t(pl, nxt) < t
                and max_gaps
                and _used_gaps(pl, nxt) < max_gaps
            ):
                gc = _gap_closes(fz, pl, nxt)
                fr_gc[d, : len(gc)] = gc
                fr[d, FGN] = len(gc)
            fr[d, FPH] = PH_GAPS
            ph = PH_GAPS
        if ph == PH_GAPS:
            k = fr[d, FGK]
            if k > 0:
                ctl[TOP] = fr[d, FMARK]  # back from the previous filler's frame
            if k < fr[d, FGN]:
                fr[d, FGK] = k + 1
                fr[d, FMARK] = ctl[TOP]
                nxt = fr[d, FNXT]
                alt = _closed(
                    fz, pl, ctl, par, nxt, _open_t(pl, nxt), 0.0, fr_gc[d, k, 0], fr_gc[d, k, 1]
                )
                if alt >= 0:
                    fr[depth, FS] = alt
                    fr[depth, FPH] = PH_ENTER
                    depth += 1
                continue
            fr[d, FPH] = PH_CALL
            ph = PH_CALL
        if ph == PH_CALL:
            fr[d, FPH] = PH_RETURNED
            if fr[d, FNXT] >= 0:
                fr[depth, FS] = fr[d, FNXT]
                fr[depth, FPH] = PH_ENTER
                depth += 1
            continue
        if ph == PH_RETURNED:
            ctl[TOP] = fr[d, FKEEP]
            fr[d, FO] += 1
            fr[d, FPH] = PH_OPTION
            continue
