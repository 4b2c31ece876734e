"""Stage 6 of the estimator (beyond the paper): refinement by least squares on the facets'
lengths and normals (estimation.refine), started from the joins — the leading few candidates
when no join is exact (normals off their bins' centres), and the chosen join at the end."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from estimation.budget import WorkBudget
from estimation.profile import Profile
from estimation.stages.common import JoinCandidate, chi_square, facet_positions, residual
from estimation.stages.fillers import relax_fillers


def refine_items(prof: Profile, faces, order, step_deg: float):
    """The profile's facets in order, for estimation.refine: each face (with the length the
    profile gives it: a filler's sliding may have moved its end) and each filler as a free
    vector. Also the facet index of each face of ``order``."""
    from estimation.refine import Filler

    if prof.n_facets == len(order):
        return [faces[f] for f in order], list(range(len(order)))
    pos = facet_positions(faces, order, prof, step_deg)
    items = []
    for j in range(prof.n_facets):
        if j in pos:
            items.append(replace(faces[order[pos.index(j)]], length=float(prof.lengths[j])))
        else:
            items.append(Filler((float(prof.dx[j]), float(prof.dz[j]))))
    return items, pos


def refine_candidates(
    candidates: list[JoinCandidate],
    faces,
    best: JoinCandidate,
    V: np.ndarray,
    mask: np.ndarray,
    step_deg: float,
    noise: tuple[float, float],
    tol_max: float,
    budget: WorkBudget,
) -> tuple[JoinCandidate, bool]:
    """Exact data, no join exact: normals off their bins' centres, and the best join before
    refinement need not be the best after. The leading four candidates refined (fillers
    relaxed first, and taken unrefined if that reproduces V), the best kept: (best, refined).
    A refined best leaves its lengths and normals in ``faces``."""
    from estimation.refine import refine_profile

    refined = False
    start = [(f.length, f.alpha_deg) for f in faces]
    for c in candidates[:4]:
        if budget.exhausted(0.5):
            continue
        trial = [
            replace(f, length=start[k][0] + c.ext[k], alpha_deg=start[k][1])
            for k, f in enumerate(faces)
        ]
        c_prof = c.profile
        if c_prof.n_facets > len(faces):
            # fillers: relaxed first (their depth), then refined with the faces — unless the
            # relaxed join already reproduces V
            c_prof, c_Vm = relax_fillers(c_prof, trial, c.order, V, mask, step_deg, c.ext)
            r_max, r_rrms = residual(c_Vm, V, mask)
            if r_max <= tol_max:
                best = JoinCandidate(r_rrms, r_max, c.order, c_prof, c_Vm, c.ext)
                for k, f in enumerate(faces):
                    f.length, f.alpha_deg = start[k]
                refined = False
                break
        items, pos = refine_items(c_prof, trial, c.order, step_deg)
        fit = refine_profile(
            V,
            step_deg,
            items,
            noise,
            uncertainty=False,
            max_nfev=12,
            stop=0.5 * budget.limit,
            hold_known=True,  # exact data and a join search (not the rough path)
        )
        f_max, f_rrms = residual(fit.V_model, V, mask)
        if f_rrms < best.rms:
            best = JoinCandidate(f_rrms, f_max, c.order, fit.profile, fit.V_model, c.ext)
            for k, f in enumerate(c.order):
                faces[f].length = float(fit.lengths[pos[k]]) - c.ext[f]
                faces[f].alpha_deg = float(fit.alphas[pos[k]])
            refined = True
        if best.max <= tol_max:
            break
    return best, refined


def refine_join(
    best: JoinCandidate,
    faces,
    V: np.ndarray,
    mask: np.ndarray,
    step_deg: float,
    noise: tuple[float, float],
    uncertainty: bool,
    hold_known: bool,
    budget: WorkBudget,
) -> tuple[JoinCandidate, np.ndarray | None] | None:
    """The chosen join refined with the rest of the budget: (the refined join, each vertex's
    standard deviation or None), its lengths and normals left in ``faces``, or None (``faces``
    unchanged) when the fit is no better than the join."""
    from estimation.refine import refine_profile

    items, pos = refine_items(best.profile, faces, best.order, step_deg)
    fit = refine_profile(
        V,
        step_deg,
        items,
        noise,
        uncertainty=uncertainty,
        stop=budget.limit,
        hold_known=hold_known,
    )
    if not fit.rms < best.rms:
        return None
    rmax, rrms = residual(fit.V_model, V, mask)
    for k, f in enumerate(best.order):
        faces[f].length = float(fit.lengths[pos[k]])
        faces[f].alpha_deg = float(fit.alphas[pos[k]])
    return replace(
        best, rms=rrms, max=rmax, profile=fit.profile, V_model=fit.V_model
    ), fit.vertex_std


#: Δχ² over the measured samples (σ of each from the noise model) that fillers must buy to
#: stay: below it the same faces without them fit V as well, and the simpler profile is kept
#: (3 σ, the threshold the adaptive planner tells joins apart by; docs/estimator.md §4.3)
FILLER_CHI2 = 9.0


def without_fillers_if_as_good(
    best: JoinCandidate,
    candidates: list[JoinCandidate],
    start_faces,
    V: np.ndarray,
    mask: np.ndarray,
    step_deg: float,
    noise: tuple[float, float],
    uncertainty: bool,
    budget: WorkBudget,
) -> tuple[JoinCandidate, list, np.ndarray | None] | None:
    """Noisy data, the chosen join ``best`` has fillers (facets no main face shows): the best
    join of the faces alone among ``candidates`` (``start_faces``: the faces as the join search
    left them, before any candidate's extensions), refined with the rest of the budget, when
    its χ² is within :data:`FILLER_CHI2` of ``best``'s — (that join, its faces, each vertex's σ
    or None) — else None. A filler the data need (a hidden facet that moves a shadow edge) buys
    far more than that; one that only stands in for noisy occluders (a crevasse no light
    reaches: the adaptive benchmark's seed 1355359843) buys nothing."""
    plain = [c for c in candidates if c.profile.n_facets == len(start_faces)]
    if not plain:
        return None
    c = min(plain, key=lambda c: c.rms)
    trial = [replace(f, length=f.length + c.ext[k]) for k, f in enumerate(start_faces)]
    fit = refine_join(
        c, trial, V, mask, step_deg, noise, uncertainty, hold_known=False, budget=budget
    )
    cand, vstd = fit if fit is not None else (c, None)
    gain = chi_square(cand.V_model, V, mask, noise) - chi_square(best.V_model, V, mask, noise)
    return (cand, trial, vstd) if gain < FILLER_CHI2 else None
