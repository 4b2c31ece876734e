"""Stage 2 of the estimator (paper §3.5): join the main faces so every occluder lies on the
profile — the join search (estimation.join) inside the work budget, first with every occluder
met, then allowing misses and (exact data) fillers; a rough surface with too many faces for any
search is split into pieces for annealing instead (estimation.anneal)."""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from estimation import budget as work
from estimation.budget import WorkBudget
from estimation.join import JoinFace, JoinResult, vertices_of
from estimation.join import search_joins as _search_joins
from estimation.stages.common import face_vectors, sigma_v
from estimation.stages.faces import FaceEstimate


def rough_pieces(d: np.ndarray, min_pieces: int = 2, quantile: float = 25.0) -> np.ndarray:
    """How many pieces each main face of length ``d`` (length unit) becomes on the rough-surface
    path: at least ``min_pieces``, and about one per ``quantile``-th percentile of the face
    lengths. On a real surface a bin's d(h) is the sum of several facets (on the stylus profile
    xy-1, 21 horizontal facets make one face 12× the median), and a face that long cannot cast
    or receive the shadows of 21 separate facets; two pieces for the rest keep a face free to
    be apart from its twin (docs/estimator.md §5)."""
    ell = float(np.percentile(d, quantile))
    return np.maximum(min_pieces, np.rint(d / ell)).astype(int)


def join_faces(faces: list[FaceEstimate], noise, step_deg: float) -> list[JoinFace]:
    """The join search's view of the main faces (estimation.join.JoinFace): vectors, occluders,
    half-planes and each face's tolerance in length units. ``noise``: (absolute, relative) of
    one sample of V; ``step_deg``: the grid step in degrees."""
    vectors = face_vectors(faces)
    scale = float(np.sum([f.length for f in faces]))
    half_bin = np.radians(step_deg / 4.0)
    # an occluder and the vertex it must meet are joined through other faces, each vector
    # known to its length's noise and, unless shadows refined it, its normal's half bin: every
    # face's tolerance carries the whole chain's error, not only its own
    chain = float(
        np.sum(
            [
                3.0 * float(sigma_v(f.length, noise))
                + (0.0 if f.alpha_refined else f.length * half_bin)
                for f in faces
            ]
        )
    )
    jfaces = []
    for f, w in zip(faces, vectors, strict=True):
        jfaces.append(
            JoinFace(
                vector=w,
                right=tuple(o.rel for o in f.occluders if o.side == "right"),
                left=tuple(o.rel for o in f.occluders if o.side == "left"),
                either=tuple((o.rel, o.rel_alt) for o in f.occluders if o.side == "either"),
                right_hp=f.right_hp,
                left_hp=f.left_hp,
                partial=f.partial,
                tol=max(1e-7 * scale, 3 * max((o.std for o in f.occluders), default=0.0)) + chain,
            )
        )
    return jfaces


def search_joins(budget: WorkBudget, stop: float, faces, max_joins, max_nodes, **kw) -> JoinResult:
    """The join search (estimation.join.search_joins) inside the work budget: its node budget is
    the smaller of ``max_nodes`` and what the work left until the level ``stop`` (units) buys,
    so where it stops is counted, never timed. The wall-clock guard is its deadline (an outer
    guard only); the nodes visited are charged."""
    nodes = int(min(max_nodes, max(0.0, (stop - budget.used) / work.NODE_UNITS)))
    res = _search_joins(faces, max_joins, nodes, deadline=budget.guard_at, **kw)
    budget.charge(res.nodes * work.NODE_UNITS)
    if not res.exhausted:
        budget.guard()  # remembered if the deadline was the guard's
    return res


def _zigzag(faces) -> tuple[int, ...]:
    """Alternate descending (alpha <= 90°) and ascending faces, steepest first."""
    desc = sorted((k for k, f in enumerate(faces) if f.alpha_deg <= 90), key=lambda k: faces[k].m)
    asc = sorted((k for k, f in enumerate(faces) if f.alpha_deg > 90), key=lambda k: -faces[k].m)
    out = []
    while desc or asc:
        if desc:
            out.append(desc.pop(0))
        if asc:
            out.append(asc.pop(0))
    return tuple(out)


def misses_note(misses: int) -> str:
    return (
        f"{misses} occluding vertex/vertices lie on no join of the main faces "
        "(a facet the light never reaches, or noise)"
    )


@dataclass
class JoinSearch:
    """What the join stage hands on: the faces it joined (the main faces, or on a rough surface
    their pieces), their vectors, their join search view (``jfaces``, of the main faces), the
    search's result (never empty: a zigzag when nothing satisfied the occluders), the occluders
    it had to leave unmet, and the work level its searches stop at (later searches share it)."""

    faces: list[FaceEstimate]
    vectors: np.ndarray
    jfaces: list[JoinFace]
    scale: float  # the faces' total length
    n_occluders: int
    result: JoinResult
    misses: int
    many: bool  # too many main faces for the join search: split into pieces
    stop: float


def find_joins(
    faces: list[FaceEstimate],
    noise: tuple[float, float],
    step_deg: float,
    budget: WorkBudget,
    max_joins: int,
    max_nodes: int,
    max_search_faces: int,
    notes: list[str],
) -> JoinSearch:
    """The joins of ``faces`` that meet their occluders, allowing one more unmet occluder at a
    time (with exact data also two fillers) until some join is found or the search's share of
    the budget (30 %) is spent. Notes what it had to give up."""
    exact = noise == (0.0, 0.0)
    vectors = face_vectors(faces)
    scale = float(np.sum([f.length for f in faces]))
    jfaces = join_faces(faces, noise, step_deg)
    n_occ = sum(len(f.occluders) for f in faces)
    result = JoinResult([], [], 0, True)
    misses = 0
    join_stop = budget.mark(0.3)
    many = len(faces) > max_search_faces
    if many:
        # a rough surface: no join search can finish, and one facet per bin is too coarse —
        # split every face into pieces and search orders on V directly (estimation.anneal)
        n_main = len(faces)
        pieces = rough_pieces(np.array([f.length for f in faces]))
        faces = [
            replace(f, length=f.length / k, occluders=[])
            for f, k in zip(faces, pieces, strict=True)
            for _ in range(k)
        ]
        vectors = face_vectors(faces)
        notes.append(
            f"{n_main} main faces: too many for the join search; split into {len(faces)} pieces "
            "and ordered on V by annealing"
        )
    for misses in range(0, 0 if many else n_occ + 1):
        result = search_joins(budget, join_stop, jfaces, max_joins, max_nodes, allow_misses=misses)
        if result.orders or budget.past(join_stop):
            break
        if exact:
            # a facet the light never reaches leaves a hole in the chain: allow fillers
            result = search_joins(
                budget,
                join_stop,
                jfaces,
                max_joins,
                max_nodes,
                allow_misses=misses,
                max_gaps=2,
            )
            if result.orders:
                break
    if not result.orders:
        # nothing satisfies the occluders within the budget: start from a zigzag that alternates
        # descending and ascending faces (shadows like a rough surface's), then search on V
        order0 = _zigzag(faces)
        result.orders = [order0]
        result.extensions = [tuple(0.0 for _ in faces)]
        result.vertices = [vertices_of(order0, vectors)]
        if not many:
            notes.append("the join search found no order within its budget")
    if misses:
        notes.append(misses_note(misses))
    return JoinSearch(faces, vectors, jfaces, scale, n_occ, result, misses, many, join_stop)
