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

The search runs compiled (estimation._join_kernel); its Python reference, the same rules in
the same order, is tests/reference/join_search.py.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from estimation import linalg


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
    vertices: list[np.ndarray] = field(default_factory=list)  # each join's vertices (fillers too)


#: the most faces the search takes (its reach tables hold 2^n subsets)
MAX_FACES = 20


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
    """All orders of ``faces`` (up to ``max_joins``) in which every occluder lies on a vertex and
    no vertex rises above a grazing ray, allowing up to ``allow_misses`` unmet occluders.
    ``deadline`` (time.perf_counter() value) stops the search like the node budget does (the
    estimator passes only its wall-clock outer guard here: its stops count nodes, not time).
    ``max_gaps`` allows that many filler facets (never lit, so absent from V) between faces,
    each placed where a left occluder of the next face says its start must be; ``min_gaps``
    keeps only the joins with at least that many (a search that allows one more filler than the
    last one then reports only what the last could not). The same profile reached through two
    options is reported once. ``either_left``: the left readings of "either" occluders also
    place fillers, extensions and open faces' ends (as left occluders do).
    The search is compiled (estimation._join_kernel: numba; the same rules in the same order
    as the Python reference in tests/reference/join_search.py). It takes 1 to
    :data:`MAX_FACES` faces: its reach tables hold every subset of them."""
    if not 0 < len(faces) <= MAX_FACES:
        raise ValueError(f"the join search takes 1 to {MAX_FACES} faces, not {len(faces)}")
    return _search_joins_compiled(
        faces, max_joins, max_nodes, allow_misses, deadline, max_gaps, min_gaps, either_left
    )


def _rows(arrays, width: int) -> tuple[np.ndarray, np.ndarray]:
    """Concatenate per-face arrays of ``width`` columns, with offsets (n + 1,)."""
    parts = [np.asarray(a, float).reshape(-1, width) for a in arrays]
    off = np.zeros(len(parts) + 1, np.int64)
    off[1:] = np.cumsum([len(a) for a in parts])
    rows = np.concatenate(parts) if parts else np.zeros((0, width))
    return np.ascontiguousarray(rows.reshape(-1, width), dtype=float), off


def _search_joins_compiled(
    faces, max_joins, max_nodes, allow_misses, deadline, max_gaps, min_gaps, either_left
) -> JoinResult:
    from estimation import _join_kernel as K

    n = len(faces)
    unit = np.array([f.vector / np.hypot(*f.vector) for f in faces], float).reshape(n, 2)
    length = np.array([float(np.hypot(*f.vector)) for f in faces])
    tol = np.array([f.tol for f in faces], float)
    part = np.array([f.partial for f in faces], np.bool_)
    R, roff = _rows([np.array(f.right).reshape(-1, 2) for f in faces], 2)
    L, loff = _rows([np.array(f.left).reshape(-1, 2) for f in faces], 2)
    ER, eoff = _rows([np.array([qr for qr, _ in f.either]).reshape(-1, 2) for f in faces], 2)
    EL, _ = _rows([np.array([ql for _, ql in f.either]).reshape(-1, 2) for f in faces], 2)
    LL, lloff = _rows(
        [np.array([*f.left, *(ql for _, ql in f.either)]).reshape(-1, 2) for f in faces], 2
    )
    none = np.zeros((0, 3))
    RH, rhoff = _rows([none if f.right_hp is None else f.right_hp for f in faces], 3)
    LH, lhoff = _rows([none if f.left_hp is None else f.left_hp for f in faces], 3)
    masks = np.arange(1 << n)
    bits = (masks[:, None] >> np.arange(n)[None, :]) & 1
    sums = linalg.matmul(bits, length[:, None] * unit)  # order-fixed (estimation.linalg)
    npart = bits[:, part].sum(axis=1).astype(np.int64) if part.any() else np.zeros(1 << n, np.int64)
    ray = linalg.matmul(bits * part[None, :], unit)
    fz = (
        unit,
        length,
        tol,
        part,
        R,
        roff,
        L,
        loff,
        ER,
        EL,
        eoff,
        RH,
        rhoff,
        LH,
        lhoff,
        sums,
        npart,
        ray,
        LL,
        lloff,
        np.array([max(float(length.sum()), 1e-300)]),
    )
    vmax = n + max_gaps + 2
    pmax = len(R) + len(ER) + 1
    amax = (len(ER) + 1) * vmax
    nl_max = int(np.max(np.diff(lloff))) if n else 0
    omax = 2 + nl_max * (5 * vmax + 1) + 2 * pmax + amax
    cap = K.pool_slots(n)
    while True:
        pool = K.make_pool(cap, n, vmax, pmax, amax)
        ctl = np.zeros(6, np.int64)
        ctl[K.EXHAUSTED] = 1
        par = np.array(
            [n, max_joins, max_nodes, allow_misses, max_gaps, cap, min_gaps, int(either_left)],
            np.int64,
        )
        mj = max(int(max_joins), 1)
        out_order = np.zeros((mj, n), np.int64)
        out_ext = np.zeros((mj, n))
        out_verts = np.zeros((mj, vmax + 1, 2))
        out_nv = np.zeros(mj, np.int64)
        out_miss = np.zeros(mj, np.int64)
        K.search(
            fz,
            pool,
            ctl,
            par,
            np.inf if deadline is None else float(deadline),
            omax,
            pmax * vmax,
            out_order,
            out_ext,
            out_verts,
            out_nv,
            out_miss,
        )
        if not ctl[K.OVERFLOW]:
            break
        # more states alive at once than pool_slots allows for (never seen): the pool only
        # holds them, so the search again with a bigger one finds the same
        cap *= 2
    k = int(ctl[K.NOUT])
    return JoinResult(
        orders=[tuple(int(v) for v in out_order[j]) for j in range(k)],
        extensions=[tuple(float(v) for v in out_ext[j]) for j in range(k)],
        nodes=int(ctl[K.NODES]),
        exhausted=bool(ctl[K.EXHAUSTED]),
        misses=[int(v) for v in out_miss[:k]],
        vertices=[out_verts[j, : out_nv[j]].copy() for j in range(k)],
    )


def vertices_of(order, vectors: np.ndarray, extensions=None) -> np.ndarray:
    """Vertex coordinates (n+1, 2) of a join, starting at (0, 0); ``extensions`` adds δ_k along
    each face k (in face index order)."""
    w = vectors[list(order)].astype(float).copy()
    if extensions is not None:
        for t, k in enumerate(order):
            L = np.hypot(*w[t])
            w[t] *= (L + extensions[k]) / L
    return np.vstack([[0.0, 0.0], np.cumsum(w, axis=0)])
