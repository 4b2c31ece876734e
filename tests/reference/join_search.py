"""The join search of estimation/join.py in pure Python: the reference that the compiled search
(estimation._join_kernel) is checked against, rule for rule and in the same order
(tests/estimation/test_join_kernel.py). Not used at run time: it is ~20× slower.

Each placement builds an immutable state (:class:`_State`) from its parent's: the vertices
(relative to their rigid group's origin), the right half-planes, the pending right occluders,
the misses and the faces whose hidden end is still open. The rules are estimation/join.py's
docstring and docs/estimator.md §3.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from estimation.join import JoinFace, JoinResult


def _hp_violated(points: np.ndarray, anchor: np.ndarray, hp: np.ndarray, tol: float, right: bool):
    if hp is None or hp.size == 0 or points.size == 0:
        return False
    d = points - anchor
    u = d[:, :1] * hp[None, :, 0] - d[:, 1:] * hp[None, :, 1]
    if right:
        return bool((u < hp[None, :, 2] - tol).any())
    return bool((u > hp[None, :, 2] + tol).any())


def _near(points: np.ndarray, target: np.ndarray, tol: float) -> bool:
    if points.size == 0:
        return False
    return bool(np.min(np.hypot(points[:, 0] - target[0], points[:, 1] - target[1])) <= tol)


_UNSET = object()  # a value not computed yet (None is a result)
_MAX_OPEN = 3  # faces whose hidden end is pinned later, at most this many at once


@dataclass
class _State:
    """The search's state after a prefix of placements (immutable by convention: copied)."""

    order: tuple[int, ...]
    delta: tuple[float | None, ...]
    hidden: tuple[str | None, ...]
    pts: np.ndarray  # (t+1, 2) vertex positions, relative to their group's origin
    grp: np.ndarray  # (t+1,) rigid group of each vertex (a new group after an open face)
    H: np.ndarray  # (K, 4) right half-planes: sin, cos, u_B absolute, group
    H_tol: np.ndarray  # (K,)
    # pending right occluders (x, z, tol, grp, alternatives): met when a vertex of the group
    # reaches (x, z) or one of the alternative targets (an (K, 2) array or None)
    pend: tuple[tuple, ...]
    misses: int
    opens: tuple[int, ...]  # placed faces whose end is hidden and not yet pinned, innermost last
    starts: tuple[int, ...] = ()  # index in pts of each placed face's start vertex
    gaps: tuple[tuple[float, float] | None, ...] = ()  # filler vector placed before each face
    parent: _State | None = None  # the state of the prefix one face shorter

    def ancestor(self, t: int) -> _State | None:
        """The state of this prefix's first ``t`` placements (None if not kept)."""
        st = self
        while st is not None and len(st.order) > t:
            st = st.parent
        return st if st is not None and len(st.order) == t else None

    @property
    def open_t(self) -> int | None:
        """The innermost open face (its end is the origin of the newest group)."""
        return self.opens[-1] if self.opens else None


def _empty_state() -> _State:
    return _State(
        (), (), (), np.zeros((1, 2)), np.zeros(1, int), np.zeros((0, 4)), np.zeros(0), (), 0, ()
    )


def _vertex_ok(pt, g, H, H_tol, pend, misses):
    """A new vertex against the half-planes and pending occluders of its group: returns the
    remaining pending list and misses, or None if a half-plane is broken."""
    if H.shape[0]:
        sel = H[:, 3] == g
        if sel.any():
            u = pt[0] * H[sel, 0] - pt[1] * H[sel, 1]
            if (u < H[sel, 2] - H_tol[sel]).any():
                return None
    out = []
    px, pz = float(pt[0]), float(pt[1])
    for item in pend:
        x, z, tol, pg, alts = item
        if pg == g:
            if math.hypot(px - x, pz - z) <= tol:
                continue
            if alts is None:
                if px > x + tol:
                    misses += 1
                    continue
            else:
                if np.min(np.hypot(px - alts[:, 0], pz - alts[:, 1])) <= tol:
                    continue
                if px > max(x, float(alts[:, 0].max())) + tol:
                    misses += 1
                    continue
        out.append(item)
    return out, misses


def _double_shadow_targets(q_abs, earlier: np.ndarray, left_anchor, e) -> np.ndarray | None:
    """Where a later vertex must be for an opposite-side ("either") run to be two shadows at
    once: one at the face's end from a vertex Q_R on the right and one at its start from a
    vertex Q_L on the left. The loss is then σ_R(φ_a) + σ_L(φ_b), and its grazing lines (right
    reading) are still concurrent, at q = Q_R − M(Q_L − v_s) with M the reflection that keeps the
    face's direction e and flips its normal n (docs/estimator.md §2). So for each earlier
    vertex Q_L: Q_R = q + M(Q_L − v_s)."""
    if earlier.size == 0:
        return None
    n = np.array([-e[1], e[0]])
    r = earlier - left_anchor
    m = np.outer(r @ e, e) - np.outer(r @ n, n)
    return q_abs + m


def _left_like(face: JoinFace) -> tuple[np.ndarray, ...]:
    """The left occluders of a face and the left readings of its "either" occluders: where a
    vertex before the face may be. Used to generate the search's options (a filler up to it, an
    extension, an open face closed by it); _place still decides which reading holds."""
    return face.left + tuple(np.asarray(q_l) for _, q_l in face.either)


def _place(
    st: _State,
    faces,
    unit,
    length,
    f: int,
    d: float | None,
    side: str | None,
    allow: int,
    gap=None,
) -> _State | None:
    """Place face f after the prefix of ``st``; None if a constraint breaks (or too many
    misses). ``d`` is the face's extension δ (None: end hidden, left open), ``side`` where the
    hidden part is ("start", "end" or None); ``gap`` a filler facet's vector placed first (a
    facet the light never reaches, which V cannot show)."""
    face = faces[f]
    t = len(st.order)
    g = int(st.grp[-1])
    e = unit[f]
    misses = st.misses
    pts, grp, pend0 = st.pts, st.grp, st.pend
    if gap is not None:
        G = pts[-1] + np.asarray(gap)
        res = _vertex_ok(G, g, st.H, st.H_tol, pend0, misses)
        if res is None:
            return None
        pend0, misses = res
        pts = np.concatenate((pts, G[None, :]))
        grp = np.concatenate((grp, (g,)))
    S = pts[-1]
    s_index = len(pts) - 1
    earlier = pts[:-1][grp[:-1] == g]
    la = S + (d or 0.0) * e if side == "start" else S
    if face.left_hp is not None and face.left_hp.size and earlier.size:
        if _hp_violated(earlier, la, face.left_hp, face.tol, right=False):
            return None
    for q in face.left:
        if not _near(earlier, la + q, face.tol):
            misses += 1
    if misses > allow:
        return None
    if d is None:  # open: the end starts a new rigid group at its own origin
        end, g_end = np.zeros(2), g + 1
        opens = st.opens + (t,)
    else:
        end, g_end = S + (length[f] + d) * e, g
        opens = st.opens
    ra = end - (d or 0.0) * e if side == "end" else end
    H, H_tol = st.H, st.H_tol
    res = _vertex_ok(end, g_end, H, H_tol, pend0, misses)
    if res is None:
        return None
    pend, misses = res
    if misses > allow:
        return None
    if d is not None:
        for q in face.right:
            pend.append((float(ra[0] + q[0]), float(ra[1] + q[1]), face.tol, g_end, None))
        for q_r, q_l in face.either:
            if not _near(earlier, la + q_l, face.tol):
                pend.append(
                    (
                        float(ra[0] + q_r[0]),
                        float(ra[1] + q_r[1]),
                        face.tol,
                        g_end,
                        _double_shadow_targets(ra + q_r, earlier, la, e),
                    )
                )
        if face.right_hp is not None and face.right_hp.size:
            hp = face.right_hp
            uB = hp[:, 2] + ra[0] * hp[:, 0] - ra[1] * hp[:, 1]
            rows = np.empty((len(hp), 4))
            rows[:, :2] = hp[:, :2]
            rows[:, 2] = uB
            rows[:, 3] = g_end
            H = np.concatenate((H, rows))
            H_tol = np.concatenate((H_tol, np.full(len(hp), face.tol)))
    return _State(
        st.order + (f,),
        st.delta + (d,),
        st.hidden + (side,),
        np.concatenate((pts, end[None, :])),
        np.concatenate((grp, (g_end,))),
        H,
        H_tol,
        tuple(pend),
        misses,
        opens,
        st.starts + (s_index,),
        st.gaps + (None if gap is None else (float(gap[0]), float(gap[1])),),
        st,
    )


def _replay(
    faces, unit, length, order, delta, hidden, allow, gaps=None, start: _State | None = None
) -> _State | None:
    """Rebuild the state of a prefix whose extensions are all known (after an open face closes).
    ``start``: the unchanged state of its first few placements, to go on from (the placements
    before the face that changed are the same)."""
    st = start if start is not None else _empty_state()
    gaps = gaps or (None,) * len(order)
    for k in range(len(st.order), len(order)):
        st = _place(st, faces, unit, length, order[k], delta[k], hidden[k], allow, gaps[k])
        if st is None:
            return None
    return st


def _try_close(st: _State, faces, unit, length) -> float | None:
    """δ of the innermost open face from one of its right occluders meeting a vertex placed
    after it (relative to its unknown end, so the meeting must lie along its direction)."""
    t_open = st.open_t
    f = st.order[t_open]
    g_open = st.grp[st.starts[t_open]] + 1
    if st.grp[-1] != g_open:
        return None
    after = st.pts[st.grp == g_open][::-1]  # newest first
    # and the pending right occluders of the faces after it: a vertex still to come (two
    # faces' grazing rays meeting at one hidden wall's top, reached by a filler later)
    ahead = [(x, z) for x, z, _, pg, alts in st.pend if pg == g_open and alts is None]
    if ahead:
        after = np.concatenate((after, np.array(ahead)))
    e = unit[f]
    for q in (*faces[f].right, *(qr for qr, _ in faces[f].either)):
        for off in after:
            r = length[f] * e + q - off
            along = float(r @ e)
            perp = abs(float(r[0] * e[1] - r[1] * e[0]))
            dlt = along - length[f]
            if perp <= faces[f].tol and dlt >= -faces[f].tol:
                return max(dlt, 0.0)
    return None


def _try_close_pair(st: _State, faces, unit, length, f: int) -> tuple[float, float] | None:
    """(δ_a, δ_f) for the open face a and the partial face f just placed after it (with its
    measured length): a right occluder q of a meeting f's end gives
    δ_a e_a + δ_f e_f = q − o (o: f's end relative to a's measured end), two equations."""
    t_open = st.open_t
    a = st.order[t_open]
    if st.grp[-1] != st.grp[st.starts[t_open]] + 1:
        return None
    ea, ef = unit[a], unit[f]
    det = ea[0] * ef[1] - ea[1] * ef[0]
    if abs(det) < 1e-9:
        return None
    off = st.pts[-1]
    tol = max(faces[a].tol, faces[f].tol)
    for q in (*faces[a].right, *(qr for qr, _ in faces[a].either)):
        r = q - off
        da = (r[0] * ef[1] - r[1] * ef[0]) / det
        df = (ea[0] * r[1] - ea[1] * r[0]) / det
        if da >= -tol and df >= -tol and (da > tol or df > tol):
            return max(float(da), 0.0), max(float(df), 0.0)
    return None


def _gap_closes(st: _State, faces, unit, length) -> list[np.ndarray]:
    """Filler vectors that close the open face a through a hidden facet: one of a's right
    occluders meets the newest vertex, which fixes the unknown group origin E; a's measured end
    S_a + L_a e_a and E are then joined by a filler (a facet the light never reaches). V leaves
    one degree of freedom (how far a extends before the filler); stages.fillers.relax_fillers picks
    it."""
    t_open = st.open_t
    f = st.order[t_open]
    if t_open + 1 >= len(st.order) or st.gaps[t_open + 1] is not None:
        return []
    g_open = st.grp[st.starts[t_open]] + 1
    if st.grp[-1] != g_open:
        return []
    out = []
    for q in (*faces[f].right, *(qr for qr, _ in faces[f].either)):
        for off in st.pts[st.grp == g_open]:  # the group's origin (the next face's start) too
            gap = q - off
            if gap[0] > faces[f].tol:
                out.append(gap)
    return out


class _SubsetReach:
    """Which points the faces still to place can reach from the current end: the sums of their
    vectors over every subset (a face placed later can come in any order, so any subset can
    precede a given vertex). A partial face adds L·e plus any extension δ ≥ 0 along e — a ray;
    a subset with two or more partial faces is taken to reach anything (a 2-D cone)."""

    def __init__(self, unit, length, partial) -> None:
        n = len(unit)
        self.n = n
        self.masks = np.arange(1 << n)
        bits = (self.masks[:, None] >> np.arange(n)[None, :]) & 1  # (2^n, n)
        vec = np.array([length[k] * unit[k] for k in range(n)]).reshape(n, 2)
        self.sums = bits @ vec
        part = np.array(partial, bool)
        self.npart = bits[:, part].sum(axis=1) if part.any() else np.zeros(1 << n, int)
        # the direction of the one partial face of a subset (when there is exactly one)
        e = np.array(unit).reshape(n, 2)
        self.ray = (bits * part[None, :]) @ e
        self._by_remaining: dict[int, tuple] = {}

    def _subsets(self, rmask: int) -> tuple:
        got = self._by_remaining.get(rmask)
        if got is None:
            subs = self.masks[(self.masks & ~rmask) == 0]
            npart = self.npart[subs]
            got = (self.sums[subs], npart, self.ray[subs], bool(np.any(npart >= 2)))
            self._by_remaining[rmask] = got
        return got

    def unreachable(self, st: _State, remaining: list[int]) -> int:
        """How many pending occluders of the current group no later vertex can meet."""
        rmask = 0
        for k in remaining:
            rmask |= 1 << k
        sums, npart, ray, cone = self._subsets(rmask)
        g = st.grp[-1]
        end = st.pts[-1]
        misses = 0
        for x, z, tol, pg, alts in st.pend:
            if pg != g:
                continue
            targets = np.array([[x, z]]) if alts is None else np.vstack([[x, z], alts])
            ok = False
            for T in targets:
                if cone:
                    ok = True
                    break
                w = (T - end)[None, :] - sums
                d0 = np.hypot(w[:, 0], w[:, 1])
                along = w[:, 0] * ray[:, 0] + w[:, 1] * ray[:, 1]
                perp = np.abs(w[:, 0] * ray[:, 1] - w[:, 1] * ray[:, 0])
                hit = np.where(npart == 0, d0 <= tol, (perp <= tol) & (along >= -tol))
                if hit.any():
                    ok = True
                    break
            misses += not ok
        return misses


def search_joins(
    faces: list[JoinFace],
    max_joins: int = 256,
    max_nodes: int = 200_000,
    allow_misses: int = 0,
    deadline: float | None = None,
    max_gaps: int = 0,
    min_gaps: int = 0,
    either_left: bool = False,
) -> JoinResult:
    """The reference search (estimation.join.search_joins's arguments). All orders of
    ``faces`` (up to ``max_joins``) in which every occluder lies on a vertex and no vertex
    rises above a grazing ray, allowing up to ``allow_misses`` unmet occluders.
    ``deadline`` (time.perf_counter() value) stops the search like the node budget does (the
    estimator passes only its wall-clock outer guard here: its stops count nodes, not time).
    ``max_gaps`` allows that many filler facets (never lit, so absent from V) between faces, each
    placed where a left occluder of the next face says its start must be."""
    n = len(faces)
    unit = [f.vector / np.hypot(*f.vector) for f in faces]
    length = [float(np.hypot(*f.vector)) for f in faces]
    out = JoinResult([], [], 0, True)
    nodes = 0
    stop = False
    reach = _SubsetReach(unit, length, [f.partial for f in faces])
    scale = max(sum(length), 1e-300)

    def closed(st: _State, t_open: int, d_open: float, gap=None) -> _State | None:
        delta = list(st.delta)
        delta[t_open] = d_open
        gaps = st.gaps
        if gap is not None:
            gaps = list(gaps)
            gaps[t_open + 1] = (float(gap[0]), float(gap[1]))
        return _replay(
            faces,
            unit,
            length,
            st.order,
            delta,
            st.hidden,
            allow_misses,
            gaps,
            st.ancestor(t_open),
        )

    def finish(st: _State):
        nonlocal stop
        while st.open_t is not None:  # an end-hidden face never pinned keeps its measured length
            st = closed(st, st.open_t, 0.0)
            if st is None:
                return
        pts = st.pts
        pend = st.pend
        if max_gaps and pend and sum(gp is not None for gp in st.gaps) < max_gaps:
            # a trailing filler: the profile ends at an unmet right-side occluder (or one of the
            # readings of an "either" one) that every unmet occluder agrees on — several faces'
            # grazing rays often meet at that one hidden vertex
            g = int(st.grp[-1])
            targets = [
                T
                for x, z, _, pg, alts in pend
                if pg == g
                for T in ([np.array([x, z])] if alts is None else [np.array([x, z]), *alts])
            ]
            for T in targets:
                if T[0] <= pts[-1, 0] + pend[0][2]:
                    continue
                res = _vertex_ok(np.asarray(T, float), g, st.H, st.H_tol, pend, 0)
                if res is not None and not res[0] and res[1] == 0:
                    pts = np.vstack([pts, T])
                    pend = ()
                    break
        m = st.misses + len(pend)
        if m > allow_misses:
            return
        if pts.shape[0] - 1 - n < min_gaps:
            return
        if any(
            v.shape == pts.shape and float(np.max(np.abs(v - pts))) <= 1e-12 * scale
            for v in out.vertices
        ):
            return  # the same profile through another option: it would take a place of the cap
        ext = [0.0] * n
        for f, d in zip(st.order, st.delta, strict=True):
            ext[f] = float(d or 0.0)
        out.orders.append(st.order)
        out.extensions.append(tuple(ext))
        out.vertices.append(pts.copy())
        out.misses.append(m)
        if len(out.orders) >= max_joins:
            stop = True

    def dfs(st: _State):
        nonlocal nodes, stop
        if stop:
            return
        if len(st.order) == n:
            finish(st)
            return
        t = len(st.order)
        if st.pend and (not max_gaps or sum(gp is not None for gp in st.gaps) >= max_gaps):
            # a pending occluder that no choice of the faces still to place can reach is a miss
            # already (no filler left to bridge to it)
            remaining = [k for k in range(n) if k not in st.order]
            if st.misses + reach.unreachable(st, remaining) > allow_misses:
                return
        closed0 = _UNSET  # st with its open face closed at δ = 0, made once per node if needed
        for f in range(n):
            if f in st.order:
                continue
            nodes += 1
            if nodes > max_nodes or (
                deadline is not None and nodes % 128 == 0 and time.perf_counter() > deadline
            ):
                stop = True
                out.exhausted = False
                return
            face = faces[f]
            lefts = _left_like(face) if either_left else face.left
            options: list[tuple[float | None, str | None, tuple[int, float] | None]] = [
                (0.0, None, None)
            ]
            if face.partial and len(st.opens) < _MAX_OPEN:
                options.append((None, "end", None))
                S = st.pts[-1]
                known = st.pts[:-1][st.grp[:-1] == st.grp[-1]]
                for q in lefts:
                    for P in known:
                        r = P - S - q
                        along = float(r @ unit[f])
                        perp = abs(float(r[0] * unit[f][1] - r[1] * unit[f][0]))
                        if perp <= face.tol and along >= -face.tol:
                            options.append((max(along, 0.0), "start", None))
                # a hidden start that the face's own occluders do not see: its end is the vertex
                # a pending right occluder of an earlier face waits for
                for x, z, _, pg, alts in st.pend:
                    if pg != st.grp[-1]:
                        continue
                    for T in [(x, z)] if alts is None else [(x, z), *alts]:
                        r = np.asarray(T, float) - S
                        along = float(r @ unit[f]) - length[f]
                        perp = abs(float(r[0] * unit[f][1] - r[1] * unit[f][0]))
                        if perp <= face.tol and along > face.tol:
                            options.append((along, "start", None))
            if st.open_t is not None and lefts:
                for da, df in _close_options(faces, st, unit, length, f, either_left):
                    side = "start" if face.partial else None
                    options.append((df if face.partial else 0.0, side, (st.open_t, da)))
                if max_gaps and sum(gp is not None for gp in st.gaps) < max_gaps:
                    for gvec in _close_gap_options(faces, st, unit, length, f):
                        options.append((0.0, None, (st.open_t, 0.0, gvec)))
            if max_gaps and t == 0 and lefts:
                # a leading filler: the profile starts at this face's left occluder
                for q in lefts:
                    if -q[0] > face.tol:
                        options.append((0.0, None, ("gap", -np.asarray(q))))
            if max_gaps and t > 0 and lefts:
                used = sum(gp is not None for gp in st.gaps)
                # after an open face the filler starts at its measured end (V does not fix how
                # deep a hidden groove goes; stages.fillers.relax_fillers slides that vertex)
                # — or, with the open face left open, at a vertex of its own group (its end
                # included: the far wall's left occluder is the open face's hidden end)
                if st.open_t is not None and closed0 is _UNSET:
                    closed0 = closed(st, st.open_t, 0.0)
                bases = [st] if st.open_t is None else [st, closed0]
                for gs in bases:
                    if used >= max_gaps or gs is None:
                        continue
                    end = gs.pts[-1]
                    # the current end too: a groove whose far wall starts lower than its rim
                    known = gs.pts[gs.grp == gs.grp[-1]]
                    for i, q in enumerate(lefts):
                        # an "either" occluder's left reading only from the current end (the
                        # far wall of a groove whose hidden bottom lies below its rim): from
                        # every vertex, its many readings that are not the vertex tripled the
                        # search's nodes
                        for P in known if i < len(face.left) else (end,):
                            gvec = P - q - end
                            if gvec[0] > face.tol:
                                options.append((0.0, None, ("gap", gvec, gs)))
            if max_gaps and t > 0 and st.pend and st.open_t is None:
                if sum(gp is not None for gp in st.gaps) < max_gaps:
                    # a hidden wall up to a pending right occluder: the occluder is the
                    # filler's far end, where this face starts (its left side unseen)
                    end, g = st.pts[-1], st.grp[-1]
                    for x, z, tol, pg, _ in st.pend:
                        if pg == g and x > end[0] + tol:
                            options.append((0.0, None, ("gap", np.array([x, z]) - end)))
            for d, side, merge in options:
                if merge is not None and merge[0] == "gap":
                    src = merge[2] if len(merge) > 2 else st
                    nxt = _place(src, faces, unit, length, f, d, side, allow_misses, merge[1])
                elif merge is not None:
                    gvec = merge[2] if len(merge) > 2 else None
                    before = gvec is not None and merge[0] + 1 == t  # the filler precedes f
                    base = closed(st, merge[0], merge[1], None if before else gvec)
                    nxt = (
                        None
                        if base is None
                        else _place(
                            base,
                            faces,
                            unit,
                            length,
                            f,
                            d,
                            side,
                            allow_misses,
                            gvec if before else None,
                        )
                    )
                else:
                    nxt = _place(st, faces, unit, length, f, d, side, allow_misses)
                    if nxt is not None and nxt.open_t is not None and nxt.open_t < t:
                        c = _try_close(nxt, faces, unit, length)
                        if c is None and face.partial and d == 0.0 and side is None:
                            # a groove with both walls partial: the open face's right occluder
                            # is this face's end, and both extensions follow from it
                            pair = _try_close_pair(nxt, faces, unit, length, f)
                            if pair is not None:
                                delta = list(nxt.delta)
                                hidden = list(nxt.hidden)
                                delta[nxt.open_t], delta[t] = pair
                                hidden[t] = "start"
                                dfs_pair = _replay(
                                    faces,
                                    unit,
                                    length,
                                    nxt.order,
                                    delta,
                                    hidden,
                                    allow_misses,
                                    nxt.gaps,
                                    nxt.ancestor(nxt.open_t),
                                )
                                if dfs_pair is not None:
                                    dfs(dfs_pair)
                                if stop:
                                    return
                        while c is not None and nxt is not None:
                            nxt = closed(nxt, nxt.open_t, c)
                            c = (
                                _try_close(nxt, faces, unit, length)
                                if nxt is not None and nxt.open_t is not None
                                else None
                            )
                        if nxt is None:
                            pass
                        elif (
                            nxt.open_t is not None
                            and nxt.open_t < t
                            and max_gaps
                            and sum(gp is not None for gp in nxt.gaps) < max_gaps
                        ):
                            for gvec in _gap_closes(nxt, faces, unit, length):
                                alt = closed(nxt, nxt.open_t, 0.0, gvec)
                                if alt is not None:
                                    dfs(alt)
                                if stop:
                                    return
                if nxt is not None:
                    dfs(nxt)
                if stop:
                    return

    dfs(_empty_state())
    out.nodes = nodes
    return out


def _close_options(faces, st: _State, unit, length, f, either: bool = False):
    """Extensions that close the open (end-hidden) face a when face f is placed next: a left
    occluder q of f meeting a vertex P known relative to a's start fixes a's unknown end
    E = S_a + (L_a + δ_a) e_a, since f starts at E + o (o: the current end relative to E). For a
    partial f (its start hidden by δ_f) P = E + o + δ_f e_f + q gives two linear equations for
    (δ_a, δ_f) — a hidden groove bottom; otherwise P − (S_a + L_a e_a + o + q) must lie along
    e_a. Returns (δ_a, δ_f) pairs, δ_f = 0 for a face that is not partial."""
    meet = _left_meetings(faces, st, unit, length, f, either)
    if meet is None:
        return []
    a, offsets = meet
    tol = max(faces[a].tol, faces[f].tol)
    e_a = unit[a]
    out = []
    e_f = unit[f]
    det = float(e_a[0] * e_f[1] - e_a[1] * e_f[0])
    solvable = faces[f].partial and abs(det) >= 1e-9
    for rhs in offsets:
        if solvable:  # Cramer's rule for [e_a e_f] (δ_a, δ_f) = rhs
            da = (rhs[0] * e_f[1] - rhs[1] * e_f[0]) / det
            df = (e_a[0] * rhs[1] - e_a[1] * rhs[0]) / det
            if da >= -tol and df >= -tol:
                out.append((max(float(da), 0.0), max(float(df), 0.0)))
            continue
        along = float(rhs @ e_a)
        perp = abs(float(rhs[0] * e_a[1] - rhs[1] * e_a[0]))
        if perp <= tol and along >= -tol:
            out.append((max(along, 0.0), 0.0))
    return out


def _close_gap_options(faces, st: _State, unit, length, f) -> list[np.ndarray]:
    """As _close_options, but through a hidden facet: f's left occluder q meeting a vertex P
    known relative to the open face a's start fixes the unknown group origin E = P − q − o; a's
    measured end and E are joined by a filler (see _gap_closes)."""
    t_open = st.open_t
    if t_open + 1 < len(st.gaps) and st.gaps[t_open + 1] is not None:
        return []
    meet = _left_meetings(faces, st, unit, length, f, either=False)
    if meet is None:
        return []
    return [gap for gap in meet[1] if gap[0] > faces[f].tol]


def _left_meetings(faces, st: _State, unit, length, f, either: bool = False):
    """For the innermost open face a and a face f placed now: (a, offsets), one offset
    P − (S_a + L_a e_a + o + q) for each left occluder q of f and each vertex P known relative to
    a's start (o: the current end relative to a's unknown end). What an offset must be for f's
    occluder to meet P — along e_a (a longer a), or anything (a filler) — is the caller's.
    None when the current group is not a's. ``either``: the left readings of f's "either"
    occluders too (not for fillers: any offset makes one, and their many readings that are no
    vertex multiplied the search's nodes)."""
    t_a = st.open_t
    a = st.order[t_a]
    i_a = st.starts[t_a]
    if st.grp[-1] != st.grp[i_a] + 1:
        return None
    known = st.pts[: i_a + 1][st.grp[: i_a + 1] == st.grp[i_a]]
    base = st.pts[i_a] + length[a] * unit[a] + st.pts[-1]
    lefts = _left_like(faces[f]) if either else faces[f].left
    return a, [P - base - q for q in lefts for P in known]
