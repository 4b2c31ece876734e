"""Stage 4 of the estimator: filler facets — facets the light never reaches, so no main face
shows them, placed by the join search where an occluder needs a vertex. V does not fix their
depth, only how the faces beside them end: relaxed on V (slid, collapsed, grooved), tried again
when no join reproduces V (second chance, joins with one more miss and no filler), and dropped
when the faces alone reproduce V."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from estimation import budget as work
from estimation import linalg
from estimation._kernels import max_abs_diff, residuals_of, slide_scan
from estimation.budget import WorkBudget
from estimation.forward import grid_directions, visible_measure
from estimation.join import vertices_of
from estimation.profile import Profile
from estimation.stages.common import (
    JoinCandidate,
    SeenProfiles,
    face_vectors,
    facet_positions,
    residual,
)
from estimation.stages.joins import JoinSearch, search_joins


def fillers_in(prof: Profile, faces) -> bool:
    """Does the profile hold facets that are no main face (fillers)?"""
    return prof.n_facets > len(faces)


def relax_fillers(prof: Profile, faces, order, V, mask, step_deg, ext=None):
    """Slide each vertex between a filler facet and a partial face along that face's line
    (keeping its normal) to where the forward model best matches V: the extension of a face
    into a region the light never reaches is not fixed by the occluders, only by V."""
    pinned = frozenset(k for k, d in enumerate(ext or ()) if d > 1e-12)
    best = None
    starts = [prof, _collapse_fillers(prof, faces, order, step_deg)]
    grooved = _groove_fillers(prof, faces, order, V, mask, step_deg)
    if grooved is not None:
        starts.append(grooved[1])
    for start in starts:
        cand = _slide_fillers(start, faces, order, V, mask, step_deg, pinned)
        r = max_abs_diff(cand[1], V, mask)
        if best is None or r < best[0]:
            best = (r, cand)
    if best[0] > 0:
        grooved = _groove_fillers(best[1][0], faces, order, V, mask, step_deg)
        if grooved is not None and grooved[0] < 0.5 * best[0]:
            best = (grooved[0], grooved[1:])
    return best[1]


def _groove_fillers(prof: Profile, faces, order, V, mask, step_deg):
    """Each filler facet that V still sees (a straight filler between two faces is often lit)
    split into two at a vertex below it: a hidden groove of two facets the light never reaches.
    V does not fix its bottom (the horizon runs over vertices, and a vertex below the filler
    never becomes one, so the rest of V is unchanged): taken from a few points below the filler,
    the best fit kept if it halves the residual. (max residual, profile, V), or None if no
    filler was split."""
    _, sin_phi, cos_phi, past = grid_directions(float(step_deg))
    pos = set(facet_positions(faces, order, prof, step_deg))
    verts = np.stack([prof.x, prof.z], 1)
    changed = False
    r0 = max_abs_diff(visible_measure(prof, step_deg), V, mask)
    for k in range(prof.n_facets - 1, -1, -1):  # from the right: indices stay valid
        if k in pos:
            continue
        A, B = verts[k], verts[k + 1]
        span = float(np.hypot(*(B - A)))
        trials = []
        for t in (0.25, 0.5, 0.75):
            for depth in (0.5, 1.0, 2.0, 4.0, 8.0, 16.0):
                C = A + t * (B - A) - np.array([0.0, depth * span])
                trial = np.vstack([verts[: k + 1], C, verts[k + 1 :]])
                if not (np.diff(trial[:, 0]) > 0).all():
                    continue  # the filler is too steep to hold a vertex strictly inside it
                trials.append(trial)
        best = None
        if trials:
            T = np.array(trials)
            r = residuals_of(
                np.ascontiguousarray(T[:, :, 0]),
                np.ascontiguousarray(T[:, :, 1]),
                V,
                mask,
                sin_phi,
                cos_phi,
                past,
                float(step_deg),
            )
            work.charge_forward(T.shape[1] - 1, sin_phi.size, T.shape[0])
            i = int(np.argmin(r))  # the first of equal ones, as before
            best = (float(r[i]), trials[i])
        if best is not None and best[0] < 0.5 * r0:
            r0, verts, changed = best[0], best[1], True
            pos = {j + (j > k) for j in pos}
    if not changed:
        return None
    out = Profile(verts[:, 0], verts[:, 1])
    Vm = visible_measure(out, step_deg)
    return max_abs_diff(Vm, V, mask), out, Vm


def _slide_fillers(prof: Profile, faces, order, V, mask, step_deg, pinned=frozenset()):
    _, sin_phi, cos_phi, past = grid_directions(float(step_deg))
    pos = facet_positions(faces, order, prof, step_deg)
    carried = set(pos)
    verts = np.stack([prof.x, prof.z], 1)
    for k in range(prof.n_facets):
        if k in carried:
            continue
        for neighbour, j in ((k - 1, k), (k + 1, k + 1)):  # (face index, shared vertex)
            if neighbour not in carried or not (0 < j < len(verts) - 1 or len(verts) == 2):
                continue
            f = order[pos.index(neighbour)]
            if not faces[f].partial:
                continue
            if f in pinned:
                continue  # the search fixed this face's extension: its end is no free choice
            a = np.radians(faces[f].alpha_deg)
            e = np.array([np.sin(a), -np.cos(a)])
            lo = verts[j - 1, 0] if j > 0 else -np.inf
            hi = verts[j + 1, 0] if j + 1 < len(verts) else np.inf
            # t moves vertex j along e; keep x strictly between its neighbours. A coarse grid,
            # then a fine one around its best
            span = faces[f].length * 3
            best = (np.inf, 0.0)
            for ts in (np.linspace(-span, span, 121), None):
                if ts is None:
                    step = span / 60
                    ts = best[1] + np.linspace(-step, step, 41)
                r, t = slide_scan(
                    np.ascontiguousarray(verts[:, 0]),
                    np.ascontiguousarray(verts[:, 1]),
                    j,
                    float(e[0]),
                    float(e[1]),
                    ts,
                    float(lo),
                    float(hi),
                    V,
                    mask,
                    sin_phi,
                    cos_phi,
                    past,
                    float(step_deg),
                )
                work.charge_forward(len(verts) - 1, sin_phi.size, len(ts))
                if r < best[0]:
                    best = (r, t)
            verts[j] += best[1] * e
    prof = Profile(verts[:, 0], verts[:, 1])
    return prof, visible_measure(prof, step_deg)


def _collapse_fillers(prof: Profile, faces, order, step_deg) -> Profile:
    """Remove each filler facet between two faces where the faces, extended along their lines,
    meet (a partial face may grow, a fully seen one may not): the simplest hidden groove bottom.
    The caller keeps it only if the forward model then matches V better."""
    verts = np.stack([prof.x, prof.z], 1)
    changed = True
    while changed:
        changed = False
        cur = Profile(verts[:, 0], verts[:, 1])
        pos = facet_positions(faces, order, cur, step_deg)
        for k in range(1, cur.n_facets - 1):
            if k in pos or k - 1 not in pos or k + 1 not in pos:
                continue
            fa, fb = (faces[order[pos.index(j)]] for j in (k - 1, k + 1))
            A, B = verts[k - 1], verts[k + 2]  # start of the face before, end of the one after
            ea, eb = (
                np.array([np.sin(np.radians(f.alpha_deg)), -np.cos(np.radians(f.alpha_deg))])
                for f in (fa, fb)
            )
            t = linalg.solve2(np.stack([ea, eb], 1), B - A)  # A + ta·ea = B − tb·eb
            if t is None:
                continue
            ta, tb = t
            grow_a, grow_b = ta - fa.length, tb - fb.length
            tol = 1e-9 * max(fa.length, fb.length)
            if grow_a < -tol or grow_b < -tol:
                continue
            if (grow_a > tol and not fa.partial) or (grow_b > tol and not fb.partial):
                continue
            X = A + ta * ea
            if not (A[0] < X[0] < B[0]):
                continue
            verts, changed = np.vstack([verts[:k], X, verts[k + 2 :]]), True
            break
    return Profile(verts[:, 0], verts[:, 1])


def second_chance(
    candidates: list[JoinCandidate],
    seen: SeenProfiles,
    search: JoinSearch,
    measured,
    V: np.ndarray,
    mask: np.ndarray,
    step_deg: float,
    tol_max: float,
    max_joins: int,
    max_nodes: int,
    budget: WorkBudget,
) -> tuple[JoinCandidate, int | None] | None:
    """When no join reproduces V after the leading few were refined (exact data, fillers among
    the joins; at most half the time budget more): (1) every join with fillers, its fillers
    relaxed first (relax_fillers) — ranked before, the right join came 27th of 64 in one
    section, and only the first four are refined; (2) a second
    search in which the left readings of "either" occluders also place fillers, extensions and
    open faces' ends (not in the first: those options tripled the nodes of some searches that
    did not need them), no filler, one, then two (with two the joins are many more and filled
    the cap first). Returns (the first candidate that reproduces V, its unmet occluders if it
    came from the second search, else None), or None. ``candidates`` and ``seen`` grow with
    what the second search finds; a relaxed candidate replaces its join's."""
    n = len(measured)
    found_misses: dict[int, int] = {}  # candidate index -> unmet occluders (second search)

    def relax(first: int, stop: float):
        for i in sorted(range(first, len(candidates)), key=lambda i: candidates[i].rms):
            c = candidates[i]
            if c.profile.n_facets <= n:
                continue
            if budget.past(stop):
                break
            trial = [replace(f, length=f.length + c.ext[k]) for k, f in enumerate(measured)]
            r_prof, r_Vm = relax_fillers(c.profile, trial, c.order, V, mask, step_deg, c.ext)
            r_max, r_rrms = residual(r_Vm, V, mask)
            if r_rrms < c.rms:
                candidates[i] = JoinCandidate(r_rrms, r_max, c.order, r_prof, r_Vm, c.ext)
            if r_max <= tol_max:
                return candidates[i], found_misses.get(i)
        return None

    hit = relax(0, budget.mark(0.15))
    if hit is not None:
        return hit
    stop = budget.mark(0.2)
    first = len(candidates)
    for e_misses in range(0, search.misses + 1):
        found = False
        for gaps in (0, 1, 2):
            more = search_joins(
                budget,
                stop,
                search.jfaces,
                max_joins,
                max_nodes,
                allow_misses=e_misses,
                max_gaps=gaps,
                min_gaps=gaps,
                either_left=True,
            )
            for order, ext, verts, j_miss in zip(
                more.orders, more.extensions, more.vertices, more.misses, strict=True
            ):
                if seen.has(verts, 1e-12 * search.scale):
                    continue
                seen.append(verts)
                found = True
                prof = Profile(verts[:, 0], verts[:, 1])
                Vm = visible_measure(prof, step_deg)
                rmax, rrms = residual(Vm, V, mask)
                candidates.append(JoinCandidate(rrms, rmax, order, prof, Vm, ext))
                found_misses[len(candidates) - 1] = j_miss
                if rmax <= tol_max:
                    return candidates[-1], j_miss
        if found or budget.past(stop):
            break
    return relax(first, budget.mark(0.15))


def joins_without_fillers(
    search: JoinSearch,
    faces,
    lengths0: list[float],
    misses: int,
    V: np.ndarray,
    mask: np.ndarray,
    step_deg: float,
    noise: tuple[float, float],
    max_joins: int,
    max_nodes: int,
    budget: WorkBudget,
    tol_max: float,
) -> tuple[JoinCandidate, np.ndarray, np.ndarray] | None:
    """Best join (no fillers) allowing ``misses`` unmet occluders, refined or as the search gave
    it: (the candidate, its facets' lengths, their normals) or None. The candidate's ``ext``
    is meaningless (its lengths say it all). A join that reproduces V as found (max residual
    ≤ ``tol_max``) is taken unrefined: with exact data the right join matches V to rounding,
    and refining it only wanders along what V does not fix (section 2754 of the experiment: a
    normal moved 0.0008° off its bin centre, the residual 1.1e-14 → 6e-15, a vertex 1.5e-6 of
    the width off)."""
    from estimation.refine import refine_profile

    stop = 0.75 * budget.limit
    res = search_joins(budget, stop, search.jfaces, max_joins, max_nodes, allow_misses=misses)
    ranked: list[JoinCandidate] = []
    for order, ext, verts in zip(res.orders, res.extensions, res.vertices, strict=True):
        if verts.shape[0] != len(faces) + 1:
            continue
        prof = Profile(verts[:, 0], verts[:, 1])
        Vm = visible_measure(prof, step_deg)
        rmax, rrms = residual(Vm, V, mask)
        ranked.append(JoinCandidate(rrms, rmax, order, prof, Vm, ext))
    ranked.sort(key=lambda c: c.rms)
    best = None
    for c in ranked:
        if c.max <= tol_max:
            return c, c.profile.lengths, c.profile.alpha_deg
    for c in ranked[:4]:
        if budget.past(stop):
            break
        trial = [replace(faces[k], length=lengths0[k] + c.ext[k]) for k in c.order]
        fit = refine_profile(
            V,
            step_deg,
            trial,
            noise,
            uncertainty=False,
            max_nfev=30,
            stop=stop,
            hold_known=noise == (0.0, 0.0),
        )
        rmax, rrms = residual(fit.V_model, V, mask)
        if best is None or rmax < best[0].max:
            best = (
                JoinCandidate(rrms, rmax, c.order, fit.profile, fit.V_model, c.ext),
                fit.lengths,
                fit.alphas,
            )
    return best


def filler_joins_for_noise(
    search: JoinSearch,
    V: np.ndarray,
    mask: np.ndarray,
    step_deg: float,
    max_joins: int,
    max_nodes: int,
    budget: WorkBudget,
) -> list[JoinCandidate]:
    """With noise the search tries fillers only when no join without one fits V within the
    noise (a facet the light never reaches may be what is missing): the joins with fillers,
    each relaxed on V (at most half the budget)."""
    faces = search.faces
    for gap_misses in range(0, min(search.n_occluders, 2) + 1):
        gap_result = search_joins(
            budget,
            search.stop,
            search.jfaces,
            max_joins,
            max_nodes,
            allow_misses=gap_misses,
            max_gaps=2,
        )
        if gap_result.orders:
            break
    out = []
    for order, ext, verts in zip(
        gap_result.orders, gap_result.extensions, gap_result.vertices, strict=True
    ):
        if verts.shape[0] == len(faces) + 1:
            continue  # no filler: already among the candidates
        if budget.exhausted(0.5):
            break  # each relaxation costs ~300 forward models: the rest is out of budget
        prof = Profile(verts[:, 0], verts[:, 1])
        trial_faces = [replace(f, length=f.length + ext[k]) for k, f in enumerate(faces)]
        prof, Vm = relax_fillers(prof, trial_faces, order, V, mask, step_deg, ext)
        rmax, rrms = residual(Vm, V, mask)
        out.append(JoinCandidate(rrms, rmax, order, prof, Vm, ext))
    return out


def without_fillers(
    best: JoinCandidate, faces, V: np.ndarray, mask: np.ndarray, step_deg: float
) -> JoinCandidate:
    """The faces in ``best``'s order without its fillers (its extensions already in the faces'
    lengths), judged against V: the simplest profile, kept by the caller if it reproduces V
    too."""
    v = vertices_of(best.order, face_vectors(faces))
    plain = Profile(v[:, 0], v[:, 1])
    Vp = visible_measure(plain, step_deg)
    p_max, p_rms = residual(Vp, V, mask)
    return JoinCandidate(p_rms, p_max, best.order, plain, Vp, best.ext)
