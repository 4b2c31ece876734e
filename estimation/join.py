"""Step 3 of the estimator (paper §3.5): join the main faces into one cross-section.

A join is an order of the main faces along x; the profile starts at (0, 0) and each face adds its
vector w = L·e, e = (sin alpha, −cos alpha). Of the n! orders we keep those in which every
occluding vertex lies on the profile (fig. 6b): a right-side occluder of a face (found relative to
its end) must coincide with a vertex further right, a left-side one (relative to its start) with a
vertex further left; an "either" occluder (opposite-side samples, see estimation.occluders) with
one of its two readings.

The grazing rays say more than the occluders: a right-side shadow boundary B (or the end of a
fully lit face) means no vertex to the right lies above the ray from B toward phi, i.e.
u(P) = P_x sin phi − P_z cos phi >= u(B) for every later vertex P (left side: u(P) <= u(B) for
every earlier P). These half-planes prune joins that would cast shadows the data do not show —
without them a convex profile, which has no occluder at all, would leave every order open.

Faces never fully visible ("partial": d(h) < L) get an unknown extension δ >= 0. If the hidden
part is at the start, its left occluders (shifted by δ along e) fix δ against an existing vertex
at once; if at the end, the vertices after it are kept relative to its unknown end until one of
its right occluders meets one of them, which fixes δ (docs/estimator.md §3).

Search: depth-first over orders, placing faces left to right; after each placement the prefix is
checked against every constraint whose vertices are known relative to each other, and an
occluder whose x the profile has passed without meeting it ends the branch (x increases strictly).
A node costs O(n²·D) for D half-plane rays per face; faces pinned by occluders and half-planes
collapse the tree to near-linear size, while faces that nothing constrains still branch (their
order is not decided by the BRDF unless the forward model tells joins apart). Worst case
O(n!·n²·D); a node budget bounds it and the result says when it was hit.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class JoinFace:
    vector: np.ndarray  # (2,) L (sin a, -cos a)
    right: tuple[np.ndarray, ...]  # occluders relative to the end vertex
    left: tuple[np.ndarray, ...]  # occluders relative to the start vertex
    tol: float
    # pairs (q relative to the end vertex, mirror q' relative to the start vertex): one must exist
    either: tuple[tuple[np.ndarray, np.ndarray], ...] = ()
    # Half-plane rays, arrays (D, 3) of (sin phi, cos phi, u_B) with u_B relative to the anchor
    right_hp: np.ndarray | None = None
    left_hp: np.ndarray | None = None
    partial: bool = False  # never fully visible: the length may be longer than |vector|


@dataclass
class JoinResult:
    orders: list[tuple[int, ...]]
    extensions: list[tuple[float, ...]]  # δ per face (in face index order) for each order
    nodes: int
    exhausted: bool  # False when the node budget stopped the search
    misses: list[int] = field(default_factory=list)


def _hp_violated(points: np.ndarray, anchor: np.ndarray, hp: np.ndarray, tol: float, right: bool):
    if hp is None or hp.size == 0 or points.size == 0:
        return False
    d = points - anchor
    u = d[:, :1] * hp[None, :, 0] - d[:, 1:] * hp[None, :, 1]
    if right:
        return bool(np.any(u < hp[None, :, 2] - tol))
    return bool(np.any(u > hp[None, :, 2] + tol))


def _near(points: np.ndarray, target: np.ndarray, tol: float) -> bool:
    if points.size == 0:
        return False
    return bool(np.min(np.hypot(points[:, 0] - target[0], points[:, 1] - target[1])) <= tol)


def search_joins(
    faces: list[JoinFace],
    max_joins: int = 256,
    max_nodes: int = 200_000,
    allow_misses: int = 0,
) -> JoinResult:
    """All orders of ``faces`` (up to ``max_joins``) in which every occluder lies on a vertex and
    no vertex rises above a grazing ray, allowing up to ``allow_misses`` unmet occluders."""
    n = len(faces)
    unit = [f.vector / np.hypot(*f.vector) for f in faces]
    length = [float(np.hypot(*f.vector)) for f in faces]
    out = JoinResult([], [], 0, True)
    state = {"nodes": 0, "stop": False}

    # per placed position t: face index, start S, delta (None while open), hidden side
    order: list[int] = []
    start: list[np.ndarray] = []
    delta: list[float | None] = []
    hidden: list[str | None] = []

    def geometry():
        """Vertex positions and their rigid group (a group after each open face)."""
        pts = [np.zeros(2)]
        grp = [0]
        g = 0
        for t, f in enumerate(order):
            S = pts[-1]
            if delta[t] is None:
                g += 1
                pts.append(np.zeros(2))  # the open face's end: origin of the next group
            else:
                pts.append(S + (length[f] + delta[t]) * unit[f])
            grp.append(g)
        return np.array(pts), np.array(grp)

    def anchors(t, pts):
        f = order[t]
        S = pts[t]
        d = delta[t] or 0.0
        E = pts[t + 1]
        right_anchor = E - d * unit[f] if hidden[t] == "end" else E
        left_anchor = S + d * unit[f] if hidden[t] == "start" else S
        return left_anchor, right_anchor

    def validate(final: bool) -> int | None:
        """Misses of the current prefix, or None if it breaks a hard constraint."""
        pts, grp = geometry()
        misses = 0
        last = len(order)
        for t, f in enumerate(order):
            face = faces[f]
            la, ra = anchors(t, pts)
            g_left, g_right = grp[t], grp[t + 1]
            left_pts = pts[:t][grp[:t] == g_left]
            right_pts = pts[t + 2 : last + 1][grp[t + 2 : last + 1] == g_right]
            right_open = bool(np.any(grp[t + 2 : last + 1] != g_right)) or not final
            frontier_x = right_pts[-1, 0] if right_pts.size else ra[0]
            if _hp_violated(left_pts, la, face.left_hp, face.tol, right=False):
                return None
            if _hp_violated(right_pts, ra, face.right_hp, face.tol, right=True):
                return None
            for q in face.left:
                if not _near(left_pts, la + q, face.tol):
                    misses += 1
            for q in face.right:
                target = ra + q
                if _near(right_pts, target, face.tol):
                    continue
                still = right_open and not (
                    grp[last] == g_right and frontier_x > target[0] + face.tol
                )
                if not still:
                    misses += 1
            for q_r, q_l in face.either:
                if _near(left_pts, la + q_l, face.tol) or _near(right_pts, ra + q_r, face.tol):
                    continue
                target = ra + q_r
                still = right_open and not (
                    grp[last] == g_right and frontier_x > target[0] + face.tol
                )
                if not still:
                    misses += 1
            if misses > allow_misses:
                return None
        return misses

    def try_close(t_open: int) -> float | None:
        """δ of the open face at t_open from one of its right occluders meeting a later vertex."""
        f = order[t_open]
        pts, grp = geometry()
        S = pts[t_open]
        g = grp[t_open + 1]
        later = pts[t_open + 1 :][grp[t_open + 1 :] == g]  # offsets from the unknown end
        e = unit[f]
        for q in (*faces[f].right, *(qr for qr, _ in faces[f].either)):
            target = S + length[f] * e + q  # absolute: independent of δ (hidden end)
            for off in later:
                r = target - off - S
                along = float(r @ e)
                perp = abs(float(r[0] * e[1] - r[1] * e[0]))
                dlt = along - length[f]
                if perp <= faces[f].tol and dlt >= -faces[f].tol:
                    return max(dlt, 0.0)
        return None

    def dfs():
        if state["stop"]:
            return
        if len(order) == n:
            still_open = [t for t, d in enumerate(delta) if d is None]
            for t in still_open:  # an end-hidden face never pinned keeps its measured length
                delta[t] = 0.0
            m = validate(final=True)
            for t in still_open:
                delta[t] = None
            if m is not None:
                out.orders.append(tuple(order))
                ext = [0.0] * n
                for t, f in enumerate(order):
                    ext[f] = float(delta[t] or 0.0)
                out.extensions.append(tuple(ext))
                out.misses.append(m)
                if len(out.orders) >= max_joins:
                    state["stop"] = True
            return
        open_t = next((t for t, d in enumerate(delta) if d is None), None)
        for f in range(n):
            if f in order:
                continue
            state["nodes"] += 1
            if state["nodes"] > max_nodes:
                state["stop"] = True
                out.exhausted = False
                return
            face = faces[f]
            options: list[tuple[float | None, str | None]] = [(0.0, None)]
            if face.partial and open_t is None:
                options = [(0.0, None), (None, "end")]
                pts, grp = geometry()
                S = pts[-1]
                known = pts[:-1][grp[:-1] == grp[-1]]
                for q in face.left:
                    for P in known:
                        r = P - S - q
                        along = float(r @ unit[f])
                        perp = abs(float(r[0] * unit[f][1] - r[1] * unit[f][0]))
                        if perp <= face.tol and along >= -face.tol:
                            options.append((max(along, 0.0), "start"))
            groove = []  # (δ of the open face before, δ of this one): a hidden groove bottom
            if face.partial and open_t is not None and open_t == len(order) - 1:
                groove = _groove_options(faces, order, delta, unit, length, f, geometry)
                options = [(0.0, None)] + [(db, "start") for _, db in groove]
            for k_opt, (d, side) in enumerate(options):
                order.append(f)
                start.append(np.zeros(2))
                delta.append(d)
                hidden.append(side)
                closed_here = None
                if groove and k_opt > 0:
                    delta[open_t] = groove[k_opt - 1][0]
                    closed_here = open_t
                elif open_t is not None:
                    c = try_close(open_t)
                    if c is not None:
                        delta[open_t] = c
                        closed_here = open_t
                elif d is None:
                    c = try_close(len(order) - 1)
                    if c is not None:
                        delta[-1] = c
                        closed_here = len(order) - 1
                if validate(final=False) is not None:
                    dfs()
                if closed_here is not None:
                    delta[closed_here] = None
                order.pop()
                start.pop()
                delta.pop()
                hidden.pop()
                if state["stop"]:
                    return

    dfs()
    out.nodes = state["nodes"]
    return out


def _groove_options(faces, order, delta, unit, length, f, geometry):
    """A partial face f placed right after an open (end-hidden) face a: both extend to a common
    hidden vertex E = S_a + (L_a + δ_a) e_a. A left occluder q of f (shifted by δ_f) meeting a
    known vertex P gives P = E + δ_f e_f + q, two linear equations for (δ_a, δ_f)."""
    t_a = len(order) - 1
    a = order[t_a]
    pts, grp = geometry()
    S_a = pts[t_a]
    known = pts[: t_a + 1][grp[: t_a + 1] == grp[t_a]]
    M = np.stack([unit[a], unit[f]], axis=1)
    if abs(np.linalg.det(M)) < 1e-9:
        return []
    out = []
    tol = max(faces[a].tol, faces[f].tol)
    for q in faces[f].left:
        for P in known:
            rhs = P - S_a - length[a] * unit[a] - q
            da, df = np.linalg.solve(M, rhs)
            if da >= -tol and df >= -tol:
                out.append((max(float(da), 0.0), max(float(df), 0.0)))
    return out


def vertices_of(order, vectors: np.ndarray, extensions=None) -> np.ndarray:
    """Vertex coordinates (n+1, 2) of a join, starting at (0, 0); ``extensions`` adds δ_k along
    each face k (in face index order)."""
    w = vectors[list(order)].astype(float).copy()
    if extensions is not None:
        for t, k in enumerate(order):
            L = np.hypot(*w[t])
            w[t] *= (L + extensions[k]) / L
    return np.vstack([[0.0, 0.0], np.cumsum(w, axis=0)])
